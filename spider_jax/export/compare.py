"""Deviation of one run of the pass from another (numpy only): the export's and the ONNX path's checks
against ``SpiderMatcher`` (``bench/export_bench.py``, ``spider_jax.export.onnx``)."""

from __future__ import annotations

import numpy as np


def flow_pixels(a: np.ndarray, b: np.ndarray, h: int, w: int) -> np.ndarray:
    """Per-pixel distance in pixels of the ``h x w`` target image between two normalized warps ``[..., 4]``
    (their ``(x1, y1)`` halves; a normalized unit is ``w / 2`` / ``h / 2`` pixels)."""
    d = (np.asarray(a, np.float64)[..., 2:] - np.asarray(b, np.float64)[..., 2:]) * np.array([w / 2, h / 2])
    return np.sqrt((d**2).sum(-1))


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64).ravel()
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "max": float(x.max())}


def deviation(test: dict, ref: dict, size: tuple[int, int]) -> dict:
    """``test`` against ``ref`` (dicts of ``spider_jax.export.OUTPUTS``, one pair or a batch):
    finest-flow distance in pixels (median, p90, max; the warp of both orders, each in its target image,
    which is ``size`` for both), certainty absolute difference, descriptor cosine ``1 - cos`` and the
    descriptor confidence's difference relative to its max."""
    h, w = size
    flow = np.concatenate([flow_pixels(test[k], ref[k], h, w).ravel() for k in ("warp_0to1", "warp_1to0")])
    cert = np.concatenate(
        [np.abs(np.asarray(test[k]) - np.asarray(ref[k])).ravel() for k in ("certainty_0to1", "certainty_1to0")]
    )
    cos = []
    for k in ("desc0", "desc1"):
        a, b = np.asarray(test[k], np.float64), np.asarray(ref[k], np.float64)
        c = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-30)
        cos.append(1 - c.ravel())
    conf = max(
        float(np.max(np.abs(np.asarray(test[k]) - np.asarray(ref[k]))) / np.max(np.abs(np.asarray(ref[k]))))
        for k in ("desc_conf0", "desc_conf1")
    )
    return {
        "flow_px": _stats(flow),
        "certainty_abs": _stats(cert),
        "desc_1_minus_cos": _stats(np.concatenate(cos)),
        "desc_conf_rel_max": conf,
    }
