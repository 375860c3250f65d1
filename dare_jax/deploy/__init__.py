"""Taking the onboard planner to a robot: a self-contained NumPy-only bundle
(``dare-jax export-onboard``) and a replay of ROS 2 bags through it (``dare-jax onboard replay``).

Stands on ``dare_jax.onboard`` and the NumPy-only base; no JAX.
"""
