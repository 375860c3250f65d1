"""The DARE policy: graph encoder, diffusion noise model, schedule and samplers.

``config`` and ``schedule`` import only NumPy (the onboard planner shares them); the Flax
modules live in ``layers``, ``encoder``, ``noise`` and ``policy``, the samplers in
``diffusion``, the packed graph batches in ``graph_batch``.
"""
