"""Benchmarks: each ``bench_*.py`` prints one JSON object; ``python -m bench.run`` runs them all."""
