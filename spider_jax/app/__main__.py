"""``python -m spider_jax.app``: the web app (the ``spider-app`` command, :mod:`spider_jax.cli.app`)."""

if __name__ == "__main__":
    from spider_jax.cli.app import main

    raise SystemExit(main())
