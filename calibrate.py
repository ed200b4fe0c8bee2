"""``python calibrate.py ...``: the ``spider-calibrate`` command (:mod:`spider_jax.cli.calibrate`)."""

from spider_jax.cli.calibrate import CAMERA_PARAMS_ORDER, build_parser, main, parse_args  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
