"""``python -m spider_jax.export``: the ``spider-export`` command (:mod:`spider_jax.cli.export`)."""

if __name__ == "__main__":  # the command layer sits above this package: only the script imports it
    from spider_jax.cli.export import main

    raise SystemExit(main())
