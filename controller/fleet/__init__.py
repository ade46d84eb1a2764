"""The fleet link: MQTT telemetry and checkpoints, signed deployments, the monitor view."""
