"""The command line: one module per command, each with ``build_parser()`` and ``main(argv=None) -> int``.

Installed as ``spider-<command>`` (``[project.scripts]`` in ``pyproject.toml``); the same commands run as
``python train.py`` / ``eval.py`` / ``calibrate.py`` / ``convert_weights.py`` and as ``python -m`` of the
library modules they call. This package sits above every other: it imports the library, and nothing in the
library imports it.

* ``spider-match`` (:mod:`.match`): draw SPIDER matches between two images (:mod:`spider_jax.demo`).
* ``spider-eval`` (:mod:`.eval`): the two-view benchmarks with the official protocol.
* ``spider-report`` (:mod:`.report`): results files as the paper's Table 1.
* ``spider-calibrate`` (:mod:`.calibrate`): a folder of images to calibrated cameras (COLMAP).
* ``spider-from-colmap`` (:mod:`.from_colmap`): a COLMAP model and depth maps as a training layout.
* ``spider-train`` (:mod:`.train`): train the warp head or the descriptor heads.
* ``spider-train-weights`` (:mod:`.train_weights`): a training run's model as a weights directory.
* ``spider-convert`` (:mod:`.convert`): official checkpoints, or a training run, to spider_jax weights.
* ``spider-export`` (:mod:`.export`): the both-orders pass as a ``jax.export`` artefact.
* ``spider-aot`` (:mod:`.aot`): ahead-of-time compiles (memory and collectives per chip).
* ``spider-parity`` (:mod:`.parity`): compare every stage with the official code's outputs.
* ``spider-bench`` (:mod:`.bench`): speed and memory of the full released model.
* ``spider-app`` (:mod:`.app`): the web app, a Match and a Calibrate tab (:mod:`spider_jax.app`; the ``[app]``
  extra).
* ``spider-onnx`` (:mod:`.onnx`): the pass converted to ONNX and checked in ONNX Runtime (the ``[onnx]``
  extra's environment).
"""
