"""Simulation built on the robot logic's own types, so it lives beside the composition root and not in
``shared.twin``: the synthetic plant of the robot tests and benchmarks (``plant``) and the simulated
surgeon of the robot-assisted baseline (``surgeon``).  Nothing a service runs imports it."""
