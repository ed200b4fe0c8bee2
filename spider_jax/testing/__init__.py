"""Code only tests and benchmarks use: synthetic benchmark layouts (:mod:`spider_jax.testing.layouts`),
synthetic multi-view scenes and the oracle matcher (:mod:`spider_jax.testing.scenes`) and the small sharded
steps of the multi-device checks (:mod:`spider_jax.testing.workloads`). It sits on the top floor of
docs/ARCHITECTURE.md and may import anything; no product module imports it (``tests/test_layers.py``
checks that).
"""
