"""Signed deployment envelopes: Ed25519 over the robot id, the version and the policy.

An envelope is a msgpack map ``{"format", "body", "signature", "key_id"}``. ``body`` is
itself msgpack bytes (robot id, version, sha256 of the policy, the policy bytes, the
rollback flag, a deployment id) and the signature covers exactly those bytes, so there is
no canonical-encoding question: what was signed is what is parsed. Verification checks
the signature before it decodes anything inside the body, so an unsigned payload never
reaches the policy parser.

Key files are PEM: ``deploy.key`` (PKCS#8, private, created with mode 600) and
``deploy.pub`` (SubjectPublicKeyInfo). The robot trusts the public keys it is given with
``run --trust FILE``; the operator keeps the private key.
"""

from __future__ import annotations

import hashlib
import os
import stat
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)

from drivers.errors import NomadLearnError

ENVELOPE_FORMAT = "nomad-learn/deploy"
PRIVATE_KEY_NAME = "deploy.key"
PUBLIC_KEY_NAME = "deploy.pub"
# A policy file is a few hundred kB at most; anything far larger is hostile or a mistake,
# and refusing it before decoding keeps a flood of garbage cheap for the robot.
MAX_ENVELOPE_BYTES = 8 * 1024 * 1024


class SigningError(NomadLearnError):
    """Base of every key or envelope problem."""


class KeyFileError(SigningError):
    """A key file is missing, unreadable, of the wrong kind, or too open."""


class EnvelopeError(SigningError):
    """An envelope was refused; ``reason`` is a short machine-readable tag."""

    reason = "invalid"


class MalformedEnvelopeError(EnvelopeError):
    """The payload is not a deployment envelope at all (garbage, truncated, wrong format)."""

    reason = "malformed"


class UntrustedSignatureError(EnvelopeError):
    """The signature does not verify against any trusted key."""

    reason = "bad-signature"


class DigestMismatchError(EnvelopeError):
    """The signed sha256 does not match the policy bytes carried."""

    reason = "digest-mismatch"


@dataclass(frozen=True, slots=True)
class SignedPolicy:
    """The verified content of an envelope.

    Attributes:
        robot_id: the robot the operator addressed.
        version: the deployment version (monotonic per robot).
        policy_sha256: hex sha256 of ``policy``.
        policy: the policy file bytes (not yet parsed).
        rollback: the operator explicitly allows a version older than the robot's current.
        deployment_id: a random id the robot echoes in its results.
        key_id: the id of the key that signed it.
    """

    robot_id: str
    version: int
    policy_sha256: str
    policy: bytes
    rollback: bool
    deployment_id: str
    key_id: str


def key_id(public_key: Ed25519PublicKey) -> str:
    """A short, stable name for a public key: the first 16 hex of sha256 of its raw bytes."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def generate_keypair(out_dir: Path, *, overwrite: bool = False) -> tuple[Path, Path]:
    """Create ``out_dir/deploy.key`` (mode 600) and ``out_dir/deploy.pub``.

    The private key file is created with mode 600 by ``os.open`` itself, so it is never
    readable by others, not even between creation and a later ``chmod``.

    Args:
        out_dir: directory to write into (created with mode 700 if missing).
        overwrite: replace an existing key pair instead of refusing.

    Returns:
        The paths of the private and the public key.

    Raises:
        KeyFileError: the key exists and ``overwrite`` is false, or the directory cannot
            be written.
    """
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise KeyFileError(f"cannot create key directory {out_dir}: {exc.strerror}") from exc
    private_path = out_dir / PRIVATE_KEY_NAME
    public_path = out_dir / PUBLIC_KEY_NAME
    if not overwrite and (private_path.exists() or public_path.exists()):
        raise KeyFileError(
            f"{private_path} or {public_path} already exists; "
            "move it away or pass --force to replace the key pair"
        )
    private_key = Ed25519PrivateKey.generate()
    private_pem = private_key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    public_pem = private_key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    try:
        if overwrite:
            private_path.unlink(missing_ok=True)
        # O_EXCL: never write through a file (or symlink) someone else put there.
        fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        # The umask can only remove bits; fchmod makes the mode exactly 600 regardless.
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(private_pem)
            fh.flush()
            os.fsync(fh.fileno())
        tmp_pub = public_path.with_name(public_path.name + ".tmp")
        tmp_pub.write_bytes(public_pem)
        os.replace(tmp_pub, public_path)
    except OSError as exc:
        raise KeyFileError(f"cannot write key files in {out_dir}: {exc.strerror}") from exc
    return private_path, public_path


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """Load an operator's private key, refusing one that others can read.

    Raises:
        KeyFileError: missing, not an Ed25519 PEM private key, or group/world accessible.
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"cannot read private key {path}: {exc.strerror}") from exc
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(
            f"private key {path} is accessible by others (mode {stat.S_IMODE(mode):03o}); "
            f"run: chmod 600 {path}"
        )
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise KeyFileError(
            f"{path} is not a PEM private key (made by nomad-learn keygen?)"
        ) from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{path} is not an Ed25519 key")
    return key


def load_public_key(path: Path) -> Ed25519PublicKey:
    """Load a trusted public key (``deploy.pub``).

    Raises:
        KeyFileError: missing or not an Ed25519 PEM public key.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"cannot read public key {path}: {exc.strerror}") from exc
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise KeyFileError(f"{path} is not a PEM public key (deploy.pub from keygen)") from exc
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"{path} is not an Ed25519 public key")
    return key


def sign_policy(
    private_key: Ed25519PrivateKey,
    *,
    robot_id: str,
    version: int,
    policy: bytes,
    rollback: bool = False,
    deployment_id: str | None = None,
) -> bytes:
    """Build a signed envelope for one robot.

    Args:
        private_key: the operator's key.
        robot_id: the robot that may run it (others refuse it).
        version: deployment version; the robot refuses one not newer than its own unless
            ``rollback`` is set.
        policy: the policy file bytes.
        rollback: explicitly allow an older version.
        deployment_id: echoed by the robot; random if not given.

    Returns:
        The envelope bytes to publish on ``nomad/<robot_id>/deploy``.
    """
    body = msgpack.packb(
        {
            "robot_id": robot_id,
            "version": int(version),
            "policy_sha256": hashlib.sha256(policy).hexdigest(),
            "policy": bytes(policy),
            "rollback": bool(rollback),
            "deployment_id": deployment_id or uuid.uuid4().hex,
        },
        use_bin_type=True,
    )
    envelope = {
        "format": ENVELOPE_FORMAT,
        "key_id": key_id(private_key.public_key()),
        "body": body,
        "signature": private_key.sign(body),
    }
    return bytes(msgpack.packb(envelope, use_bin_type=True))


def _unpack_map(data: bytes, what: str) -> dict[str, Any]:
    try:
        value = msgpack.unpackb(data, raw=False, strict_map_key=True)
    # msgpack raises several unrelated types on hostile input (ValueError, ExtraData,
    # FormatError, StackError, TypeError for unhashable keys, UnicodeDecodeError...).
    except Exception as exc:
        raise MalformedEnvelopeError(f"{what} is not valid msgpack ({type(exc).__name__})") from exc
    if not isinstance(value, dict):
        raise MalformedEnvelopeError(f"{what} is a {type(value).__name__}, not a map")
    return value


def verify_envelope(data: bytes, trusted: dict[str, Ed25519PublicKey]) -> SignedPolicy:
    """Check an envelope's signature and digest and return what it carries.

    Robot id and version are returned, not judged: they are the robot's policy.

    Args:
        data: the raw payload received.
        trusted: public keys by :func:`key_id`.

    Raises:
        MalformedEnvelopeError: not an envelope (garbage, truncated, missing fields).
        UntrustedSignatureError: no trusted key verifies the signature.
        DigestMismatchError: the sha256 inside does not match the policy bytes.
    """
    if len(data) > MAX_ENVELOPE_BYTES:
        raise MalformedEnvelopeError(
            f"envelope of {len(data)} bytes exceeds the {MAX_ENVELOPE_BYTES} byte limit"
        )
    outer = _unpack_map(data, "envelope")
    if outer.get("format") != ENVELOPE_FORMAT:
        raise MalformedEnvelopeError(f"format is {outer.get('format')!r}, not {ENVELOPE_FORMAT!r}")
    body, signature, kid = outer.get("body"), outer.get("signature"), outer.get("key_id")
    if not isinstance(body, bytes) or not isinstance(signature, bytes) or not isinstance(kid, str):
        raise MalformedEnvelopeError("envelope needs bytes 'body', bytes 'signature', str 'key_id'")
    if not trusted:
        raise UntrustedSignatureError("this robot trusts no deployment key (run --trust FILE)")
    # The key id is only a hint: try the named key first, then every other trusted key,
    # so a renamed or re-encoded key id cannot make a valid signature fail.
    candidates = [trusted[kid]] if kid in trusted else []
    candidates += [k for name, k in trusted.items() if name != kid]
    signer = None
    for candidate in candidates:
        try:
            candidate.verify(signature, body)
        except InvalidSignature:
            continue
        signer = key_id(candidate)
        break
    if signer is None:
        raise UntrustedSignatureError(
            f"signature by key {kid[:16]!r} does not verify against any of the "
            f"{len(trusted)} trusted key(s)"
        )
    fields = _unpack_map(body, "signed body")
    robot_id, version = fields.get("robot_id"), fields.get("version")
    digest, policy = fields.get("policy_sha256"), fields.get("policy")
    rollback, dep_id = fields.get("rollback", False), fields.get("deployment_id", "")
    if (
        not isinstance(robot_id, str)
        or not isinstance(version, int)
        or isinstance(version, bool)
        or not isinstance(digest, str)
        or not isinstance(policy, bytes)
        or not isinstance(rollback, bool)
        or not isinstance(dep_id, str)
    ):
        raise MalformedEnvelopeError("signed body has missing or mistyped fields")
    actual = hashlib.sha256(policy).hexdigest()
    if actual != digest:
        raise DigestMismatchError(f"policy sha256 is {actual[:16]}..., signed {digest[:16]}...")
    return SignedPolicy(
        robot_id=robot_id,
        version=version,
        policy_sha256=digest,
        policy=policy,
        rollback=rollback,
        deployment_id=dep_id,
        key_id=signer,
    )


def load_trusted_keys(paths: list[Path] | tuple[Path, ...]) -> dict[str, Ed25519PublicKey]:
    """Load ``run --trust`` files into a key-id map.

    Raises:
        KeyFileError: any file is missing or not an Ed25519 public key.
    """
    keys: dict[str, Ed25519PublicKey] = {}
    for path in paths:
        key = load_public_key(Path(path))
        keys[key_id(key)] = key
    return keys
