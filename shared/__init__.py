"""The project's common library: messages, bus, settings, clocks, geometry, device interfaces and the twin.

Everything the four services share lives here, so a newcomer finds one definition of each
concept.  Nothing in this package steers the robot except through the interfaces it defines;
ground truth lives only in ``shared.twin`` and is read only by simulated drivers and evaluation.
"""
