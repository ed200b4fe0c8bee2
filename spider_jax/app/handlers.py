"""The web app's two requests, without the web page: :class:`SpiderApp` holds the one SPIDER matcher and
serves :meth:`~SpiderApp.match` (two images, optional intrinsics) and :meth:`~SpiderApp.calibrate` (several
images or a zip). Both raise :class:`~spider_jax.app.uploads.AppError` with a message for the page; a
request's uploads and working files live in a temporary folder of its own, removed when it ends. A
calibration's results (the files the page offers) are left in one folder, :attr:`CalibrateOutput.folder`,
which the caller removes with :func:`discard` once the page holds them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import threading

import cv2
import numpy as np

from spider_jax import demo
from spider_jax.api import Matches, MatchResult, SpiderMatcher
from spider_jax.app.uploads import MB, AppError, check_sizes, collect_images, decode_image, request_dir
from spider_jax.geometry.pose import PoseEstimate, estimate_pose

MATCHERS = ("sift", "spider")
PAIRS = ("exhaustive", "sequential:3", "retrieval:5")
CAMERA_MODELS = ("SIMPLE_RADIAL", "PINHOLE", "OPENCV")


@dataclasses.dataclass(frozen=True)
class AppSettings:
    """Limits and defaults of a :class:`SpiderApp`.

    work_root: the folder under which each request gets its temporary folder.
    max_upload_mb: the most one request may upload (and a zip may hold), in MiB.
    max_images: the most images one calibration takes. num_matches: SPIDER warp samples per pair.
    max_draw: matches drawn on the match tab's picture. weights: what the summary names as the weights.
    """

    work_root: str
    max_upload_mb: float = 100.0
    max_images: int = 30
    num_matches: int = 5000
    max_draw: int = 300
    weights: str = "random"

    @property
    def max_bytes(self) -> int:
        return int(self.max_upload_mb * MB)


@dataclasses.dataclass(frozen=True)
class MatchOutput:
    """The match tab's results: RGB uint8 pictures, the text shown, and the pose (``None`` without intrinsics)."""

    drawing: np.ndarray
    warp: np.ndarray
    certainty_0to1: np.ndarray
    certainty_1to0: np.ndarray
    status: str
    n_matches: int
    pose: dict | None = None


@dataclasses.dataclass(frozen=True)
class CalibrateOutput:
    """The calibrate tab's results, files in ``folder`` (``scene``: ``None`` without trimesh)."""

    folder: str
    scene: str | None
    preview: str | None
    model_zip: str
    summary: dict
    status: str


def parse_intrinsics(text: str | None, label: str) -> np.ndarray | None:
    """``K [3, 3]`` from ``"fx fy cx cy"``, ``"f cx cy"`` or the 9 entries of K row by row (spaces or
    commas), in pixels of the uploaded image; ``None`` for an empty text."""
    text = (text or "").replace(",", " ").strip()
    if not text:
        return None
    try:
        v = [float(x) for x in text.split()]
    except ValueError:
        raise AppError(f"intrinsics of {label}: {text!r} are not numbers") from None
    if len(v) == 3:
        v = [v[0], v[0], v[1], v[2]]
    if len(v) == 4:
        K = np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1]], np.float64)
    elif len(v) == 9:
        K = np.array(v, np.float64).reshape(3, 3)
    else:
        raise AppError(f"intrinsics of {label}: give fx fy cx cy, f cx cy or the 9 entries of K; got {len(v)} numbers")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise AppError(f"intrinsics of {label}: focal lengths must be positive and K's last row 0 0 1")
    return K


def certainty_picture(certainty) -> np.ndarray:
    """RGB uint8 of a ``[h, w]`` certainty map in ``[0, 1]`` (OpenCV's turbo map: blue 0, red 1)."""
    grey = np.clip(np.round(np.asarray(certainty, np.float32) * 255), 0, 255).astype(np.uint8)
    return cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)[..., ::-1].copy()


def pose_report(m: Matches, est: PoseEstimate) -> dict:
    """The relative pose (camera 0 to camera 1) of :func:`~spider_jax.geometry.pose.estimate_pose` as numbers."""
    if not est.ok:
        return {"ok": False, "matches": len(m), "inliers": 0}
    R, t = est.R, est.t.ravel()
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return {"ok": True, "matches": len(m), "inliers": int(est.inliers.sum()), "rotation_deg": round(angle, 3),
            "R": np.round(R, 6).tolist(), "t_direction": np.round(t, 6).tolist(),
            "E": np.round(tx @ R, 6).tolist()}  # fmt: skip


def discard(folder: str | None) -> None:
    """Remove a results folder (:attr:`CalibrateOutput.folder`); nothing for ``None``."""
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


class SpiderApp:
    """The requests of the web app around one SPIDER matcher (``None``: SIFT calibration only), one at a
    time (a lock: the page queues them too)."""

    def __init__(self, matcher: SpiderMatcher | None, settings: AppSettings):
        self.matcher, self.settings = matcher, settings
        self._lock = threading.Lock()

    # ---------------------------------------------------------------------------------------- match
    def match(self, file0, file1, intrinsics0: str = "", intrinsics1: str = "", seed: int = 0) -> MatchOutput:
        """Match two uploaded images. ``intrinsics1`` empty: image 1 shares ``intrinsics0``."""
        if not file0 or not file1:
            raise AppError("upload two images (image 0 and image 1)")
        if self.matcher is None:
            raise AppError("no SPIDER model is loaded (start the app with --weights DIR or --random-weights)")
        check_sizes([file0, file1], self.settings.max_bytes)
        img0, img1 = decode_image(file0, "image 0"), decode_image(file1, "image 1")
        K0 = parse_intrinsics(intrinsics0, "image 0")
        K1 = parse_intrinsics(intrinsics1, "image 1")
        K1 = K0 if K1 is None else K1
        if (K0 is None) != (K1 is None):
            raise AppError("give the intrinsics of image 0 too (or leave both empty)")
        import jax

        with self._lock:
            result = self.matcher.match(img0, img1, K0, K1)
            m = self.matcher.match_keypoints(result, jax.random.key(seed), self.settings.num_matches)
        return self._match_output(img0, img1, result, m)

    def _match_output(self, img0, img1, result: MatchResult, m: Matches) -> MatchOutput:
        pose = None
        n_desc = int((m.source == 0).sum())
        status = f"{len(m)} matches ({n_desc} descriptor, {len(m) - n_desc} warp)"
        if m.K0 is not None:
            pose = pose_report(m, estimate_pose(m.kpts0_res, m.kpts1_res, m.K0, m.K1))
            if pose["ok"]:
                status += f"; relative pose: {pose['inliers']} inliers, rotation {pose['rotation_deg']:.2f} deg"
            else:
                status += "; relative pose: no essential matrix found"
        drawing = demo.draw_matches(img0, img1, m, self.settings.max_draw)
        return MatchOutput(drawing=drawing, warp=demo.draw_warp(img0, img1, result),
                           certainty_0to1=certainty_picture(result.certainty_0to1),
                           certainty_1to0=certainty_picture(result.certainty_1to0),
                           status=status, n_matches=len(m), pose=pose)  # fmt: skip

    # ------------------------------------------------------------------------------------ calibrate
    def calibrate(self, files, matcher="sift", pairs="exhaustive", camera_model="SIMPLE_RADIAL", progress=None):
        """Calibrate the uploaded images (files and zips of images) with :func:`spider_jax.sfm.pipeline.calibrate`.
        ``progress``: a bar factory (:class:`~spider_jax.sfm.pipeline.CalibrationOptions`) or ``None``."""
        if matcher not in MATCHERS:
            raise AppError(f"unknown matcher {matcher!r}; use one of {', '.join(MATCHERS)}")
        if matcher == "spider" and self.matcher is None:
            raise AppError("no SPIDER model is loaded: use the SIFT matcher")
        folder = tempfile.mkdtemp(prefix="result-", dir=self._root())
        try:
            with request_dir(self._root()) as work:
                images = os.path.join(work, "images")
                collect_images(files, images, self.settings.max_bytes, 2, self.settings.max_images)
                with self._lock:
                    summary = self._calibrate(images, os.path.join(work, "out"), matcher, pairs, camera_model, progress)
                return self._calibrate_output(os.path.join(work, "out"), folder, summary)
        except BaseException:
            discard(folder)
            raise

    def _root(self) -> str:
        os.makedirs(self.settings.work_root, exist_ok=True)
        return self.settings.work_root

    def _calibrate(self, images: str, out: str, matcher: str, pairs: str, camera_model: str, progress) -> dict:
        from spider_jax.sfm import CalibrationError, pipeline
        from spider_jax.sfm.matching import CachedSiftMatcher

        if matcher == "spider":
            from spider_jax.matchers import SpiderPairMatcher

            pair_matcher = SpiderPairMatcher(self.matcher, num=self.settings.num_matches, encode_once=True)
        else:
            pair_matcher = CachedSiftMatcher()
        options = pipeline.CalibrationOptions(
            pairs=pairs, camera_model=camera_model, progress=progress or False,
            config={"weights": self.settings.weights} if matcher == "spider" else None,
        )  # fmt: skip
        try:
            return pipeline.calibrate(images, out, pair_matcher, options)
        except CalibrationError as e:
            raise AppError(f"calibration failed: {e}") from None
        except ValueError as e:  # a bad option (pairs, camera model)
            raise AppError(str(e)) from None

    @staticmethod
    def _calibrate_output(out: str, folder: str, summary: dict) -> CalibrateOutput:
        model_zip = shutil.make_archive(os.path.join(folder, "colmap_model"), "zip", out, summary["model"])
        files = {}
        for name in ("scene.glb", "preview.png", "summary.json"):
            if os.path.exists(os.path.join(out, name)):
                files[name] = shutil.copy(os.path.join(out, name), os.path.join(folder, name))
        status = (f"registered {summary['registered']} of {summary['n_images']} images, "
                  f"{summary['points3d']} points, mean reprojection error "
                  f"{summary['mean_reprojection_error']:.2f} px")  # fmt: skip
        if summary.get("unregistered"):
            status += "; not registered: " + ", ".join(summary["unregistered"][:10])
        summary = json.loads(json.dumps(summary))  # plain JSON types for the page
        return CalibrateOutput(folder, files.get("scene.glb"), files.get("preview.png"), model_zip, summary, status)
