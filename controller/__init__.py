"""The brain, in layers from the command line down: cli, fleet (MQTT, deployments), runtime
(the tick, the loop and its safety), learning (the paper's method), policy, perception, and the
task rules (tasks, names)."""
