"""``python -m spider_jax.aot``: the ``spider-aot`` command (:mod:`spider_jax.cli.aot`)."""

if __name__ == "__main__":  # the command layer sits above this package; imported by name, at run time only
    import importlib

    raise SystemExit(importlib.import_module("spider_jax.cli.aot").main())
