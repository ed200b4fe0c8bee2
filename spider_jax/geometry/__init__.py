"""Geometry: coordinate conventions (``coords``), relative pose and its metrics (``pose``), homography
estimation and its metrics (``homography``). Import the submodules directly; ``pose`` and ``homography``
need OpenCV, ``coords`` does not."""
