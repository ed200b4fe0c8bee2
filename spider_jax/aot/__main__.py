"""``python -m spider_jax.aot``: the ``spider-aot`` command (:mod:`spider_jax.cli.aot`)."""

if __name__ == "__main__":  # the command layer sits above this package: only the script imports it
    from spider_jax.cli.aot import main

    raise SystemExit(main())
