"""The two runtimes that drive the same node classes: lockstep (one process, simulated clock,
deterministic by seed) and live (the service processes over Zenoh, real time)."""
