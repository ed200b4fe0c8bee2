"""code only tests and benchmarks use; no product module imports it"""
