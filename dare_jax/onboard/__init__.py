"""The onboard planner: NumPy only (no JAX, no Flax), for a robot's CPU.

``weights`` reads and writes the exported weight files; the planner itself builds on it.
"""
