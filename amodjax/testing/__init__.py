"""Oracles for tests and benchmarks: a NumPy reference simulator solving both LPs with HiGHS."""
