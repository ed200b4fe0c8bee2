"""``python convert_weights.py ...``: the ``spider-convert`` command (:mod:`spider_jax.cli.convert`)."""

from spider_jax.cli.convert import build_parser, main, parse_args  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
