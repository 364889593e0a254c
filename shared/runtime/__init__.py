"""Runtimes that drive the logic classes: the lockstep (simulated clock, one process) runtime.

The Zenoh runtime is the set of service processes (``services/*/service.py``); both wire the same
node classes to a bus (``ZenohBus`` there, ``LocalBus`` here).
"""
