"""Training metrics: warp EPE / PCK, descriptor matching accuracy (jittable), JSON-lines log, progress line.

Pixel units: an end-point error of normalized ``(dx, dy)`` on an ``H x W`` image is
``||(dx W / 2, dy H / 2)||`` pixels (:mod:`spider_jax.geometry.coords`).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

PCK_THRESHOLDS_PX = (1, 3, 5)


def warp_metrics(flow, x1, prob) -> dict:
    """EPE (px) and PCK@1/3/5 px of a full-resolution warp over the GT-valid pixels.

    Args:
      flow, x1: ``[B, H, W, 2]`` predicted / GT warps (normalized); prob: ``[B, H, W]`` GT validity (0/1).

    Returns:
      ``{'epe_px', 'pck1', 'pck3', 'pck5', 'valid_frac'}`` scalars (0 when no pixel is valid).
    """
    h, w = prob.shape[1:]
    scale = jnp.array([w / 2, h / 2], jnp.float32)
    epe = jnp.linalg.norm((jax.lax.stop_gradient(flow) - x1) * scale, axis=-1)
    mask = prob > 0.5
    n = jnp.maximum(jnp.sum(mask), 1)
    out = {"epe_px": jnp.sum(jnp.where(mask, epe, 0.0)) / n, "valid_frac": jnp.mean(mask)}
    for t in PCK_THRESHOLDS_PX:
        out[f"pck{t}"] = jnp.sum(mask & (epe < t)) / n
    return out


def _gather(fmap, corres):
    """``fmap [B, H, W, D]`` at integer ``corres [B, N, 2]`` ``(x, y)`` → ``[B, N, D]``."""
    b, h, w = fmap.shape[:3]
    idx = corres[..., 1] * w + corres[..., 0]
    return jnp.take_along_axis(fmap.reshape(b, h * w, -1), idx[..., None], axis=1)


def matching_accuracy(desc0, desc1, corres0, corres1, valid):
    """Fraction of positives whose nearest neighbour among the ``N`` sampled descriptors of the other
    image (both directions averaged) is their GT match. ``desc [B, H, W, D]``, ``corres [B, N, 2]``."""
    d0, d1 = _gather(jax.lax.stop_gradient(desc0), corres0), _gather(jax.lax.stop_gradient(desc1), corres1)
    sim = jnp.einsum("bnd,bmd->bnm", d0, d1)
    diag = jnp.arange(sim.shape[1])
    hit = 0.5 * ((jnp.argmax(sim, -1) == diag) + (jnp.argmax(sim, -2) == diag))
    return jnp.sum(jnp.where(valid, hit, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def mean_metrics(history: list[dict]) -> dict:
    """Per-key mean of host metric dicts (``finite`` → all)."""
    out = {}
    for k in history[0]:
        vals = np.asarray([h[k] for h in history])
        out[k] = bool(vals.all()) if vals.dtype == bool else float(vals.mean())
    return out


class MetricsLog:
    """Appends one JSON object per line to ``workdir/metrics.jsonl``; keeps what it wrote in ``rows``.

    Only process 0 of a multi-host run writes the file (every process keeps ``rows``)."""

    def __init__(self, workdir: str):
        self.path = os.path.join(workdir, "metrics.jsonl")
        self.rows: list[dict] = []

    def write(self, step: int, split: str, metrics: dict) -> dict:
        row = {"step": int(step), "split": split, **{k: _jsonable(v) for k, v in metrics.items()}}
        if jax.process_index() == 0:
            with open(self.path, "a") as f:
                f.write(json.dumps(row) + "\n")
        self.rows.append(row)
        return row


def _jsonable(v):
    v = np.asarray(v).item()
    return None if isinstance(v, float) and not math.isfinite(v) else v


class Progress:
    """A plain progress line per log step: step, loss, the head's main metric, speed and ETA."""

    def __init__(self, name: str, total: int, start: int, stream=sys.stdout):
        self.name, self.total, self.stream = name, total, stream
        self.t0, self.s0 = time.perf_counter(), start

    def line(self, step: int, metrics: dict, split: str = "train") -> str:
        rate = (time.perf_counter() - self.t0) / max(step - self.s0, 1)
        keys = [k for k in ("loss", "epe_px", "pck3", "match_acc", "grad_norm") if k in metrics]
        parts = " ".join(f"{k} {metrics[k]:.4g}" for k in keys)
        eta = rate * (self.total - step)
        text = f"[{self.name}] {split} step {step}/{self.total} {parts} | {rate:.2f} s/step, eta {eta:.0f} s"
        print(text, file=self.stream, flush=True)
        return text
