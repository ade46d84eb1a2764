"""The brain: perception, tasks, learners, control loop, policy files, MQTT link, CLI."""
