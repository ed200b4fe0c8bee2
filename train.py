"""``python train.py ...``: the ``spider-train`` command (:mod:`spider_jax.cli.train`)."""

from spider_jax.cli.train import build_parser, main  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
