"""The runtime: one tick decided (step), the loop that applies it, and its safety rules."""
