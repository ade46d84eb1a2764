"""Robot-side deployments: verify a signed policy, swap it in at a tick boundary, watch it.

The life of a deployment:

1. :meth:`DeploymentManager.submit` gets the raw payload from the MQTT link. Everything
   that can be slow or hostile (msgpack, the signature, the policy parser) runs in a worker
   thread and ends either in a ``rejected`` result with its own reason or in a *pending*
   brain. Nothing here touches the loop.
2. At the start of the next tick (:meth:`DeploymentManager.on_tick_start`, the loop's
   ``on_tick_start`` hook) the pending brain becomes ``loop.brain`` and ``accepted`` is
   published with the latency from arrival, in ticks and milliseconds.
3. :meth:`DeploymentManager.sink` (one of the loop's sinks) watches the health window:
   ``health_ticks`` ticks without a bumper contact or a failure (``failure_run``
   consecutive negative reinforcements, the tasks' failure rule) commit the deployment;
   a failure puts the previous brain back at the next tick boundary (``rolled_back``).

Versions only go forward: a version not newer than the committed one is rejected unless
the signed envelope sets ``rollback`` (``nomad-learn deploy --rollback``). One deployment
is in flight at a time; another one arriving meanwhile is rejected as ``busy``.

With ``persist_path`` (``nomad-learn run`` gives it the ``--policy`` file) a committed
policy replaces that file atomically and its version goes to ``<file>.deploy.json``, so
a restarted robot runs what was committed and still refuses older envelopes.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from controller.atomic_file import save_bytes_atomic
from controller.fleet.signing import EnvelopeError, SignedPolicy, verify_envelope
from controller.policy.file import policy_from_bytes
from controller.policy.greedy import GreedyPolicy
from controller.runtime.loop import TickRecord
from drivers.errors import NomadLearnError

log = logging.getLogger(__name__)

ACCEPTED = "accepted"
REJECTED = "rejected"
COMMITTED = "committed"
ROLLED_BACK = "rolled_back"


class DeploymentRejected(NomadLearnError):
    """A deployment was refused; ``code`` names the check that refused it."""

    def __init__(self, code: str, message: str, version: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.version = version


@dataclass(frozen=True, slots=True)
class PolicyShape:
    """What a policy must match to run on this robot.

    Attributes:
        perception_hash: content hash of the robot's perception model (its states).
        n_states: number of perceptual states.
        actions_deg_s: the turn rates the policy chooses among, in order.
        task: the task the robot runs and judges the health window by (None: any).
    """

    perception_hash: str
    n_states: int
    actions_deg_s: tuple[float, ...]
    task: str | None = None

    @classmethod
    def of(cls, pf: Any) -> PolicyShape:
        """The shape of a policy file (``PolicyFile`` or anything with its fields)."""
        task = getattr(pf, "task", None)
        return cls(
            perception_hash=str(pf.perception_hash),
            n_states=int(pf.n_states),
            actions_deg_s=tuple(float(a) for a in pf.actions_deg_s),
            task=None if task is None else str(task),
        )


@dataclass
class _Candidate:
    signed: SignedPolicy
    policy_id: str
    brain: Any
    envelope_sha256: str
    arrived_s: float
    arrived_tick: int
    verified_s: float


@dataclass
class _Active:
    candidate: _Candidate
    previous_brain: Any
    activated_tick: int
    clean_ticks: int = 0
    negative_run: int = 0
    failure: str | None = None


@dataclass(frozen=True, slots=True)
class ActivationLatency:
    """How long a deployment took from arrival on the robot to running.

    Attributes:
        version: the deployment's version.
        ticks: tick boundaries between arrival and the first tick run with the new policy
            (1: it ran from the very next tick).
        ms: wall time from arrival to the swap.
        verify_ms: of that, the time spent checking it (signature, policy, shape).
    """

    version: int
    ticks: int
    ms: float
    verify_ms: float


def state_path(policy_path: Path) -> Path:
    """Where the deployed version of ``policy_path`` is recorded."""
    return policy_path.with_name(policy_path.name + ".deploy.json")


def load_deployed_version(policy_path: Path) -> int:
    """The version last committed over ``policy_path`` (0 when none or unreadable)."""
    try:
        state = json.loads(state_path(policy_path).read_text())
    except (OSError, ValueError):
        return 0
    version = state.get("version") if isinstance(state, dict) else None
    return version if isinstance(version, int) and not isinstance(version, bool) else 0


def _write_deployed(policy_path: Path, signed: SignedPolicy, policy_id: str) -> None:

    # The version first: should the policy write fail, the robot still refuses replays.
    state = {
        "version": signed.version,
        "policy_id": policy_id,
        "policy_sha256": signed.policy_sha256,
        "key_id": signed.key_id,
        "deployment_id": signed.deployment_id,
        "committed_unix_s": round(time.time(), 3),
    }
    # Both keep the modes they had: an operator who made the policy private keeps it so.
    save_bytes_atomic(state_path(policy_path), (json.dumps(state) + "\n").encode(), keep_mode=True)
    save_bytes_atomic(policy_path, signed.policy, keep_mode=True)


def _default_load(data: bytes) -> Any:

    return policy_from_bytes(data)


def _default_brain(pf: Any) -> Any:

    return GreedyPolicy(pf)


@dataclass
class _Counters:
    received: int = 0
    accepted: int = 0
    rejected: int = 0
    committed: int = 0
    rolled_back: int = 0
    by_code: dict[str, int] = field(default_factory=dict)


class DeploymentManager:
    """Checks, swaps in, watches and commits or reverts deployed policies.

    Args:
        robot_id: this robot's id; envelopes for another robot are rejected.
        trusted_keys: public keys by key id (:func:`controller.fleet.signing.load_trusted_keys`).
        expected: the shape a policy must have (the robot's perception and actions).
        current_version: the version already running (0: none deployed yet).
        active_policy_id: id of the policy running now, for the results.
        health_ticks: clean ticks after which a deployment is committed.
        failure_run: consecutive negative reinforcements that count as a failure.
        load_policy: bytes -> policy file; raises on a bad file (policy_from_bytes).
        make_brain: policy file -> brain for ``loop.brain`` (GreedyPolicy).
        clock: monotonic seconds for the latency figures.
        refuse_reason: when set, every deployment is rejected with this reason (code
            ``not-accepting``), for instance while the robot is learning.
        persist_path: the policy file to replace with each committed policy (its
            version is kept beside it); None keeps commits in memory only.
    """

    def __init__(
        self,
        robot_id: str,
        trusted_keys: Mapping[str, Ed25519PublicKey],
        *,
        expected: PolicyShape,
        current_version: int = 0,
        active_policy_id: str | None = None,
        health_ticks: int = 100,
        failure_run: int = 5,
        load_policy: Callable[[bytes], Any] = _default_load,
        make_brain: Callable[[Any], Any] = _default_brain,
        clock: Callable[[], float] = time.monotonic,
        refuse_reason: str | None = None,
        persist_path: Path | None = None,
    ) -> None:
        if health_ticks < 1:
            raise ValueError("the health window must be at least one tick")
        self.robot_id = robot_id
        self.trusted_keys = dict(trusted_keys)
        self.expected = expected
        self.current_version = int(current_version)
        self.active_policy_id = active_policy_id
        self.health_ticks = int(health_ticks)
        self.failure_run = int(failure_run)
        self._load_policy = load_policy
        self._make_brain = make_brain
        self._clock = clock
        self.refuse_reason = refuse_reason
        self.persist_path = None if persist_path is None else Path(persist_path)
        self._persisting: set[asyncio.Task[None]] = set()
        self._publish: Callable[[Mapping[str, Any]], None] = lambda _result: None
        self._loop: Any = None
        self._tick = 0
        self._pending: _Candidate | None = None
        self._verifying = False
        self._active: _Active | None = None
        self.counters = _Counters()
        self.latencies: list[ActivationLatency] = []
        self.results: list[dict[str, Any]] = []

    # -- wiring -----------------------------------------------------------------------------

    def set_result_publisher(self, publish: Callable[[Mapping[str, Any]], None]) -> None:
        """Where results go (the MQTT link's ``publish_result``)."""
        self._publish = publish

    def attach(self, loop: Any) -> None:
        """The control loop whose ``brain`` deployments replace."""
        self._loop = loop

    @property
    def busy(self) -> bool:
        """True while a deployment is being verified, pending, or in its health window."""
        return self._verifying or self._pending is not None or self._active is not None

    # -- arrival (MQTT side) ------------------------------------------------------------------

    async def submit(self, data: bytes) -> None:
        """Handle one payload from ``deploy``: reject it or stage it for the next tick."""
        self.counters.received += 1
        arrived_s = self._clock()
        arrived_tick = self._tick
        digest = hashlib.sha256(data).hexdigest()
        if self.refuse_reason is not None:
            self._reject(digest, None, "not-accepting", self.refuse_reason)
            return
        self._verifying = True
        try:
            # The checks run in a worker thread so that a large or hostile payload costs
            # the control loop nothing; the result is applied back here, on the loop.
            signed, pf, brain = await asyncio.to_thread(self._check, data)
        except DeploymentRejected as exc:
            self._reject(digest, exc.version, exc.code, str(exc))
            return
        except Exception as exc:  # anything else a hostile payload provokes is a rejection
            log.exception("unexpected error checking a deployment")
            self._reject(digest, None, "internal", f"{type(exc).__name__}: {exc}")
            return
        finally:
            self._verifying = False
        # Checked after the signature, so that only the operator learns that it is busy.
        if self._pending is not None or self._active is not None:
            self._reject(digest, signed.version, "busy", self._busy_reason())
            return
        self._pending = _Candidate(
            signed=signed,
            policy_id=str(pf.policy_id),
            brain=brain,
            envelope_sha256=digest,
            arrived_s=arrived_s,
            arrived_tick=arrived_tick,
            verified_s=self._clock(),
        )

    def refuse_unread(self, data: bytes, reason: str) -> None:
        """Answer a deployment "busy" without checking it (a burst pushed it out)."""
        self.counters.received += 1
        self._reject(hashlib.sha256(data).hexdigest(), None, "busy", reason)

    def _busy_reason(self) -> str:
        if self._active is not None:
            done = self._active.clean_ticks
            return (
                f"version {self._active.candidate.signed.version} is in its health window "
                f"({done}/{self.health_ticks} ticks); try again when it is committed"
            )
        return "another deployment is about to start; try again in a moment"

    def _check(self, data: bytes) -> tuple[SignedPolicy, Any, Any]:
        try:
            signed = verify_envelope(data, self.trusted_keys)
        except EnvelopeError as exc:
            raise DeploymentRejected(exc.reason, str(exc)) from exc
        if signed.robot_id != self.robot_id:
            raise DeploymentRejected(
                "wrong-robot",
                f"envelope is for robot {signed.robot_id!r}, this is {self.robot_id!r}",
                signed.version,
            )
        if signed.version <= self.current_version and not signed.rollback:
            raise DeploymentRejected(
                "stale-version",
                f"version {signed.version} is not newer than the running version "
                f"{self.current_version} (deploy --rollback to go back on purpose)",
                signed.version,
            )
        if signed.version == self.current_version:
            raise DeploymentRejected(
                "stale-version", f"version {signed.version} is already running", signed.version
            )
        try:
            pf = self._load_policy(signed.policy)
        except NomadLearnError as exc:
            raise DeploymentRejected(
                "invalid-policy", f"policy file refused: {exc}", signed.version
            ) from exc
        got = PolicyShape.of(pf)
        if self.expected.task is not None and got.task != self.expected.task:
            raise DeploymentRejected(
                "wrong-task",
                f"policy is for {got.task}, this robot runs {self.expected.task} "
                "(and judges the health window by it)",
                signed.version,
            )
        problem = _shape_problem(got, self.expected)
        if problem:
            raise DeploymentRejected("wrong-shape", problem, signed.version)
        try:
            brain = self._make_brain(pf)
        except NomadLearnError as exc:
            raise DeploymentRejected(
                "invalid-policy", f"policy cannot run: {exc}", signed.version
            ) from exc
        return signed, pf, brain

    # -- the loop side ------------------------------------------------------------------------

    def on_tick_start(self, *_args: Any) -> None:
        """The tick boundary: swap a pending policy in, or put the previous one back."""
        self._tick += 1
        if self._active is not None and self._active.failure is not None:
            self._roll_back()
        candidate = self._pending
        if candidate is None:
            return
        self._pending = None
        loop = self._loop
        if loop is None:
            self._reject(
                candidate.envelope_sha256,
                candidate.signed.version,
                "internal",
                "no control loop attached",
            )
            return
        previous = loop.brain
        loop.brain = candidate.brain
        self._active = _Active(
            candidate=candidate, previous_brain=previous, activated_tick=self._tick
        )
        latency = ActivationLatency(
            version=candidate.signed.version,
            ticks=self._tick - candidate.arrived_tick,
            ms=(self._clock() - candidate.arrived_s) * 1000.0,
            verify_ms=(candidate.verified_s - candidate.arrived_s) * 1000.0,
        )
        self.latencies.append(latency)
        self.counters.accepted += 1
        self._emit(
            ACCEPTED,
            f"policy {candidate.policy_id} running from tick boundary {self._tick} "
            f"({latency.ticks} tick(s), {latency.ms:.1f} ms after arrival); "
            f"health window {self.health_ticks} ticks",
            candidate,
            code="ok",
            latency_ticks=latency.ticks,
            latency_ms=round(latency.ms, 3),
            health_ticks=self.health_ticks,
            health_window_s=round(self.health_ticks * float(getattr(loop, "period_s", 0.3)), 3),
        )

    def sink(self, record: TickRecord) -> None:
        """Watch each tick's record during a health window (a loop sink; never raises)."""
        active = self._active
        if active is None or active.failure is not None:
            return
        bumped = bool(record.bumped)
        reward = record.reward
        negative = reward is not None and float(reward) < 0
        active.negative_run = active.negative_run + 1 if negative else 0
        if bumped:
            active.failure = f"bumper contact {active.clean_ticks + 1} tick(s) after the swap"
        elif active.negative_run >= self.failure_run:
            active.failure = (
                f"{active.negative_run} consecutive negative reinforcements "
                f"{active.clean_ticks + 1} tick(s) after the swap"
            )
        if active.failure is not None:
            return
        active.clean_ticks += 1
        if active.clean_ticks >= self.health_ticks:
            self._commit()

    def _commit(self) -> None:
        active = self._active
        assert active is not None
        self._active = None
        candidate = active.candidate
        self.current_version = candidate.signed.version
        self.active_policy_id = candidate.policy_id
        self.counters.committed += 1
        reason = f"policy {candidate.policy_id} ran {self.health_ticks} ticks without a failure"
        if self.persist_path is None:
            self._emit(COMMITTED, reason, candidate, code="ok")
            return
        # The file write and fsync run in a thread: this is the loop's tick.
        task = asyncio.get_running_loop().create_task(self._persist(candidate, reason))
        self._persisting.add(task)
        task.add_done_callback(self._persisting.discard)

    async def _persist(self, candidate: _Candidate, reason: str) -> None:
        path = self.persist_path
        assert path is not None
        try:
            await asyncio.to_thread(_write_deployed, path, candidate.signed, candidate.policy_id)
        except OSError as exc:
            log.error("committed policy could not be saved to %s: %s", path, exc)
            reason += f"; NOT saved to {path} ({exc.strerror}): a restart runs the old file"
        else:
            reason += f"; saved to {path}"
        self._emit(COMMITTED, reason, candidate, code="ok")

    async def wait_persisted(self) -> None:
        """Wait for committed policies still being written (before the process exits)."""
        while self._persisting:
            await asyncio.wait(set(self._persisting))

    def _roll_back(self) -> None:
        active = self._active
        assert active is not None and active.failure is not None
        self._active = None
        if self._loop is not None:
            self._loop.brain = active.previous_brain
        self.counters.rolled_back += 1
        self._emit(
            ROLLED_BACK,
            f"{active.failure}; back to policy {self.active_policy_id or 'previous'} "
            f"(version {self.current_version})",
            active.candidate,
            code="unhealthy",
        )

    # -- results ------------------------------------------------------------------------------

    def _reject(self, digest: str, version: int | None, code: str, reason: str) -> None:
        self.counters.rejected += 1
        self.counters.by_code[code] = self.counters.by_code.get(code, 0) + 1
        log.warning("deployment rejected (%s): %s", code, reason)
        self._send(
            {
                "status": REJECTED,
                "reason": reason,
                "version": version,
                "code": code,
                "envelope_sha256": digest,
                "robot_id": self.robot_id,
            }
        )

    def _emit(self, status: str, reason: str, candidate: _Candidate, **extra: Any) -> None:
        log.info("deployment %s: %s", status, reason)
        self._send(
            {
                "status": status,
                "reason": reason,
                "version": candidate.signed.version,
                "envelope_sha256": candidate.envelope_sha256,
                "deployment_id": candidate.signed.deployment_id,
                "policy_id": candidate.policy_id,
                "robot_id": self.robot_id,
                **extra,
            }
        )

    def _send(self, result: dict[str, Any]) -> None:
        self.results.append(result)
        del self.results[:-100]
        try:
            self._publish(result)
        except Exception:  # publishing must never break the tick it runs in
            log.exception("deployment result could not be queued")


def _shape_problem(got: PolicyShape, want: PolicyShape) -> str | None:
    if got.perception_hash != want.perception_hash:
        return (
            f"policy was learnt with perception {got.perception_hash[:12]}, this robot "
            f"perceives with {want.perception_hash[:12]}"
        )
    if got.n_states != want.n_states:
        return f"policy has {got.n_states} states, this robot's perception has {want.n_states}"
    if not _same_actions(got.actions_deg_s, want.actions_deg_s):
        return (
            f"policy chooses among {list(got.actions_deg_s)} deg/s, this robot among "
            f"{list(want.actions_deg_s)}"
        )
    return None


def _same_actions(a: Sequence[float], b: Sequence[float]) -> bool:
    return len(a) == len(b) and all(abs(x - y) < 1e-9 for x, y in zip(a, b, strict=True))
