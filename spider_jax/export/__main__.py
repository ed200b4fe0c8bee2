"""``python -m spider_jax.export``: the ``spider-export`` command (:mod:`spider_jax.cli.export`)."""

if __name__ == "__main__":  # the command layer sits above this package; imported by name, at run time only
    import importlib

    raise SystemExit(importlib.import_module("spider_jax.cli.export").main())
