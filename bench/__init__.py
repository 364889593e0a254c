"""Benchmarks: each ``bench_*.py`` prints one JSON object; ``python -m bench.run`` runs them all."""

from shared.threads import configure as _configure_threads

_configure_threads()  # every benchmark: passive OpenMP waits and a thread cap, before torch loads
