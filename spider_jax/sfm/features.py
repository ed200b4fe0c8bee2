"""Dense matches to sparse keypoints shared across pairs (what COLMAP needs to build tracks).

A dense matcher's matches carry no keypoint identity: the same surface point seen in images A, B, C is
matched at slightly different sub-pixel positions in the pairs (A, B) and (B, C), so a naive export
gives every pair its own keypoints and no track ever spans three images. As hloc's ``match_dense`` and
MASt3R's COLMAP export do, every match end is snapped to a cell of a fixed per-image grid (``cell``
pixels of the original image); all ends that fall in one cell, from every pair, become one keypoint,
placed at their confidence-weighted mean. Per pair, matches between the same two cells are merged (their
confidences add up) and the matching is made one-to-one, the strongest cell pair first.

``cell = 0`` keys keypoints by their exact coordinates instead: for detector keypoints (SIFT), which are
already shared across pairs.

Two streaming passes over the cached pairs (:class:`KeypointIndex`): :meth:`add` accumulates the cells
of each image, :meth:`finalize` fixes the keypoints, :meth:`pair_matches` turns a pair's matches into
index pairs. Memory grows with the number of keypoints, never with the number of pairs: each image's
pending match ends are compacted into its cells when they outgrow its cells, and all images' are when
their total passes ``max_pending`` (so that a long capture, whose every image gets a few pairs' worth of
ends, never holds the matches of every pair until :meth:`KeypointIndex.finalize`).
"""

from __future__ import annotations

import numpy as np


def cell_keys(xy: np.ndarray, cell: float, width: int) -> np.ndarray:
    """int64 key of each point's cell (``cell > 0``) or of its exact float32 coordinates (``cell == 0``)."""
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    if cell <= 0:
        bits = np.ascontiguousarray(xy).view(np.uint32).astype(np.int64)
        return (bits[:, 0] << 32) | bits[:, 1]
    cols = int(np.ceil(width / cell)) + 1
    ij = np.floor(xy / cell).astype(np.int64)
    return ij[:, 1] * cols + ij[:, 0]


class _Accumulator:
    """Per image: unique cell keys with summed ``w x``, ``w y`` and ``w`` (compacted as it grows)."""

    def __init__(self):
        self.keys, self.sums = np.zeros(0, np.int64), np.zeros((0, 3), np.float64)
        self.pending: list = []
        self.pending_n = 0

    def add(self, keys, xy, w) -> int:
        """Returns the change of the pending count (negative when this call compacted)."""
        self.pending.append((keys, np.concatenate([xy * w[:, None], w[:, None]], 1)))
        before = self.pending_n
        self.pending_n += len(keys)
        if self.pending_n > 4 * max(len(self.keys), 1 << 16):
            self._compact()
        return self.pending_n - before

    def _compact(self) -> int:
        """Fold the pending ends into the cells; returns how many were pending."""
        if not self.pending:
            return 0
        n = self.pending_n
        keys = np.concatenate([self.keys, *[k for k, _ in self.pending]])
        sums = np.concatenate([self.sums, *[s for _, s in self.pending]])
        self.keys, inverse = np.unique(keys, return_inverse=True)
        self.sums = np.zeros((len(self.keys), 3))
        np.add.at(self.sums, inverse, sums)
        self.pending, self.pending_n = [], 0
        return n

    def finish(self):
        self._compact()
        return self.keys, self.sums


class KeypointIndex:
    """Shared keypoints of ``n_images`` images of widths ``widths`` (see the module docstring).

    Args:
      cell: grid cell in pixels of each image (a scalar or one per image); 0 = exact coordinates.
      min_conf: matches below this confidence are dropped.
      max_pending: match ends held uncompacted over all images (32 bytes each) before every image's
        pending ends are compacted (the default: 32 MB).
    """

    def __init__(self, widths, cell=4.0, min_conf: float = 0.0, max_pending: int = 1 << 20):
        n = len(widths)
        self.widths = [int(w) for w in widths]
        self.cell = np.broadcast_to(np.asarray(cell, np.float64), (n,)).copy()
        self.min_conf = min_conf
        self.max_pending = max_pending
        self.pending = 0  # match ends not yet compacted, over all images
        self.peak_pending = 0
        self._acc = [_Accumulator() for _ in range(n)]
        self.keys: list | None = None
        self.keypoints: list | None = None
        self.scores: list | None = None

    def _filter(self, kpts0, kpts1, conf):
        conf = np.asarray(conf, np.float32).reshape(-1)
        ok = np.isfinite(conf) & (conf >= self.min_conf)
        kpts0, kpts1 = np.asarray(kpts0, np.float32).reshape(-1, 2), np.asarray(kpts1, np.float32).reshape(-1, 2)
        ok &= np.isfinite(kpts0).all(1) & np.isfinite(kpts1).all(1)
        return kpts0[ok], kpts1[ok], conf[ok]

    def add(self, i: int, j: int, kpts0, kpts1, conf) -> None:
        """Pass 1: the matches of pair ``(i, j)`` (pixels, centres at ``i + 0.5``)."""
        if self.keys is not None:
            raise RuntimeError("add() after finalize()")
        kpts0, kpts1, conf = self._filter(kpts0, kpts1, conf)
        w = np.maximum(conf.astype(np.float64), 1e-6)
        for img, xy in ((i, kpts0), (j, kpts1)):
            self.pending += self._acc[img].add(
                cell_keys(xy, self.cell[img], self.widths[img]), xy.astype(np.float64), w
            )
        self.peak_pending = max(self.peak_pending, self.pending)
        if self.pending > self.max_pending:
            for acc in self._acc:
                self.pending -= acc._compact()

    def finalize(self) -> None:
        """Fix every image's keypoints: ``keypoints[i] [n_i, 2]`` float32 and ``scores[i] [n_i]``."""
        self.keys, self.keypoints, self.scores = [], [], []
        for acc in self._acc:
            keys, sums = acc.finish()
            self.keys.append(keys)
            self.keypoints.append((sums[:, :2] / sums[:, 2:]).astype(np.float32))
            self.scores.append(sums[:, 2].astype(np.float32))
        self._acc = []

    def pair_matches(self, i: int, j: int, kpts0, kpts1, conf) -> np.ndarray:
        """Pass 2: ``[m, 2]`` uint32 one-to-one keypoint indices ``(in i, in j)`` of the pair's matches."""
        if self.keys is None:
            raise RuntimeError("pair_matches() before finalize()")
        kpts0, kpts1, conf = self._filter(kpts0, kpts1, conf)
        if not len(conf):
            return np.zeros((0, 2), np.uint32)
        idx = []
        for img, xy in ((i, kpts0), (j, kpts1)):
            keys = cell_keys(xy, self.cell[img], self.widths[img])
            pos = np.searchsorted(self.keys[img], keys)
            if not (pos < len(self.keys[img])).all() or not (self.keys[img][pos] == keys).all():
                raise ValueError(f"pair ({i}, {j}) has matches that pass 1 did not see (changed cache?)")
            idx.append(pos.astype(np.int64))
        n1 = len(self.keys[j])
        pair_key, inverse = np.unique(idx[0] * n1 + idx[1], return_inverse=True)
        strength = np.bincount(inverse, weights=np.maximum(conf, 1e-6), minlength=len(pair_key))
        a, b = pair_key // n1, pair_key % n1
        order = np.argsort(-strength, kind="stable")
        a, b = a[order], b[order]
        # One-to-one, strongest first: keep a cell pair if neither cell is taken yet.
        _, first_a = np.unique(a, return_index=True)
        keep = np.zeros(len(a), bool)
        keep[first_a] = True
        a, b = a[keep], b[keep]  # still strongest first
        first_b = np.sort(np.unique(b, return_index=True)[1])
        a, b = a[first_b], b[first_b]
        return np.stack([a, b], 1).astype(np.uint32)
