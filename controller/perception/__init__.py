"""Perception: sonar scans to states with two-layer Kohonen maps, and the perception gate."""
