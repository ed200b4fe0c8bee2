"""Code only tests and benchmarks use (floor 8: no product module imports it)."""
