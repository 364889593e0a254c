"""Reliability tests: fuzzing, fault handling, safety invariants, access control (issue 9)."""
