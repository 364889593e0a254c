"""The gateway: operator UI (live views, goals, controls, status, trials) and the latency monitor."""
