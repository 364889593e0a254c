"""The four services of the system (robot, oct, inference, gateway) and the ``eyesurg`` command."""
