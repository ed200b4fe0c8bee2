"""Calibration from a folder of images: pairs, matching with an on-disk cache, dense-to-sparse keypoints
shared across pairs, a COLMAP database and mapping through pycolmap, and scores against a ground truth.

The entry point is ``calibrate.py`` (:func:`spider_jax.sfm.pipeline.calibrate`). pycolmap is optional
(``pip install -e .[sfm]``); only the database, mapping and ground-truth reading need it.
"""


class CalibrationError(Exception):
    """A bad input or a failed stage; the message says which file or stage, and what to do."""
