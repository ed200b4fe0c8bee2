"""``python eval.py ...``: the ``spider-eval`` command (:mod:`spider_jax.cli.eval`)."""

from spider_jax.cli.eval import build_parser, main, parse_args  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
