"""The composition root: the only code that wires several services together.

``eyesurg.cli`` (the ``eyesurg`` command), ``eyesurg.launcher`` (``eyesurg up``: the stack as
processes), ``eyesurg.hosts`` (which nodes run on which host, with how many threads),
``eyesurg.runtime`` (the lockstep and live runtimes), ``eyesurg.trials`` (the paper's experiment,
the soak) and ``eyesurg.sim`` (simulation that needs the robot logic's own types: the synthetic
plant of the robot tests, the simulated surgeon of the robot-assisted baseline).  ``shared/``
imports nothing from here or from ``services/``; a service imports only ``shared/`` and itself.
"""
