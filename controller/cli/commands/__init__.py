"""One module per CLI subcommand; each exposes ``register(subparsers)``.

:data:`SUMMARIES` is each command's one-line help, in the order of ``nomad-learn --help``:
the top-level help lists every command from it without importing their modules (which
bring numpy, pymunk, the compiled kernels, MQTT, the live view), and each module's parser
takes its help from it.
"""

SUMMARIES: dict[str, str] = {
    "train": "learn wall following or door traversal on the twin",
    "evaluate": "score a policy file in a map (clean ticks, failures, collisions)",
    "bench": "measure the twin, the learner or the control loop",
    "perception": "check or refit the sonar-to-state perception",
    "run": "run a policy or learn online on the twin or a Nomad 200",
    "sim": "the twin as a device: a virtual Nomad 200 on a serial line",
    "deploy": "send a signed policy to a robot over MQTT and wait for its answer",
    "monitor": "live view of a robot or the fleet: status, tick rate, stage, policy, deployments",
    "keygen": "create an Ed25519 key pair for signing deployments",
}
