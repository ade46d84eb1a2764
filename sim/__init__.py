"""The simulated Nomad 200 twin: pymunk world, sonar and bumper models, maps, the twin behind
the driver interface, and a virtual Nomad 200 answering the wire protocol on a pty."""
