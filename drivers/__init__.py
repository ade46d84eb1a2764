"""The robot's bodies behind one async interface: the pymunk twin and the Nomad 200."""
