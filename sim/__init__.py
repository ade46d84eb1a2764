"""The simulated Nomad 200 twin: pymunk world, sonar and bumper models, maps, gym env."""
