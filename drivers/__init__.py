"""The bottom layer: the driver interface every body implements, the robot's constants, the
root error, and the Nomad 200 on its serial line (codec, sans-IO session, port)."""
