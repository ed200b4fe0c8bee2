"""Image pairs to match: ``exhaustive``, ``sequential:K`` (video) and ``retrieval:K`` (global descriptors).

Pairs are index pairs ``(i, j)`` with ``i < j`` into the sorted image list: symmetric (``(j, i)`` is the
same pair) and de-duplicated by construction.

Retrieval ranks images by the cosine similarity of a global descriptor. With SPIDER it is the frozen
MASt3R encoder's output tokens, mean-pooled and L2-normalised (MASt3R-SfM retrieves from its encoder
features too; it adds a learned codebook we do not have). Without a SPIDER model (``--matcher sift``) a
colour-thumbnail descriptor is the fallback: good enough for video-like sets, weak for wide baselines.
"""

from __future__ import annotations

import numpy as np


def parse_pairs_spec(spec: str) -> tuple[str, int]:
    """``'exhaustive'`` -> ``('exhaustive', 0)``; ``'sequential:K'`` / ``'retrieval:K'`` -> ``(kind, K)``."""
    kind, _, k = spec.partition(":")
    if kind == "exhaustive" and not k:
        return kind, 0
    if kind in ("sequential", "retrieval"):
        try:
            n = int(k)
        except ValueError:
            n = 0
        if n >= 1:
            return kind, n
    raise ValueError(f"--pairs {spec!r}: use 'exhaustive', 'sequential:K' or 'retrieval:K' with K >= 1")


def _canonical(pairs) -> list[tuple[int, int]]:
    return sorted({(min(i, j), max(i, j)) for i, j in pairs if i != j})


def exhaustive_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def sequential_pairs(n: int, k: int) -> list[tuple[int, int]]:
    """Each image with the next ``k`` (images sorted by name, as video frames are)."""
    return _canonical((i, j) for i in range(n) for j in range(i + 1, min(n, i + k + 1)))


def retrieval_pairs(descriptors: np.ndarray, k: int, max_block: int = 1 << 24) -> list[tuple[int, int]]:
    """Each image with its ``k`` most similar others (cosine); the union of both directions.

    The similarities are computed a block of rows at a time (at most ``max_block`` of them, 128 MB of
    float64): memory is O(N) per row, never the O(N^2) matrix. Ties go to the lower index.
    """
    d = np.asarray(descriptors, np.float64)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    n = len(d)
    k = min(k, n - 1)
    rows = max(1, max_block // max(n, 1))
    pairs = set()
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        # One row at a time through BLAS (matrix-vector): a row's similarities do not depend on the block.
        sim = np.stack([d @ d[i] for i in range(start, stop)])
        sim[np.arange(stop - start), np.arange(start, stop)] = -np.inf
        top = np.argsort(-sim, axis=1, kind="stable")[:, :k]
        pairs.update((min(i, j), max(i, j)) for i, row in zip(range(start, stop), top.tolist()) for j in row if j != i)
    return sorted(pairs)


def make_pairs(spec: str, n: int, descriptors=None) -> list[tuple[int, int]]:
    kind, k = parse_pairs_spec(spec)
    if kind == "exhaustive":
        return exhaustive_pairs(n)
    if kind == "sequential":
        return sequential_pairs(n, k)
    if descriptors is None:
        raise ValueError("retrieval pairs need global descriptors")
    return retrieval_pairs(descriptors, k)


def thumbnail_descriptor(image: np.ndarray, size: int = 16) -> np.ndarray:
    """Fallback global descriptor: a ``size x size`` colour thumbnail, zero-mean and unit-norm per channel."""
    import cv2

    t = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA).astype(np.float64)
    t -= t.mean(axis=(0, 1))
    return (t / max(np.linalg.norm(t), 1e-12)).reshape(-1)


class SpiderGlobalDescriptor:
    """Mean-pooled, L2-normalised encoder tokens of SPIDER's backbone (the 512 resize of the matcher)."""

    def __init__(self, matcher):
        from flax import nnx

        self.matcher = matcher
        self._encode = nnx.jit(lambda model, img: model.backbone.encode(img)["out"].mean(axis=1))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        import jax.numpy as jnp

        from spider_jax.preprocess import resize_image_with_intrinsics

        img = resize_image_with_intrinsics(image, self.matcher.coarse_size).img
        d = np.asarray(self._encode(self.matcher.model, jnp.asarray(img[None])))[0].astype(np.float64)
        return d / max(np.linalg.norm(d), 1e-12)
