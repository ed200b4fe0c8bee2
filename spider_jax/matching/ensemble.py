"""The "confidence ensemble" of descriptor (FM) matches and warp samples (``spider_two_match_path``,
``spider/benchmarks.py``).

Both inputs are pixel keypoints in the same pair of images (the resolution the intrinsics refer to).

* :func:`concat` is what the official code runs and what produced the paper's numbers: every converged
  descriptor match, then every warp sample, with no filtering and no balancing.
* :func:`balanced` is the paper's description (head-wise confidence filtering, balanced counts). The paper
  gives no constants; the ones here are ours and are documented on the function.

Pixel conventions differ between the heads as in the official pipeline: descriptor matches are integer
pixel indices (centre of pixel ``i`` at ``i``), warp samples are continuous with centres at ``i + 0.5``.
``fm_offset=0.5`` shifts the descriptor matches onto the warp convention (off by default, to reproduce).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

FM, WARP = 0, 1  # values of EnsembleMatches.source


class EnsembleMatches(NamedTuple):
    """Matches of an ensemble.

    kpts0, kpts1: ``[N, 2]`` float32 pixels ``(x, y)`` in image 0 / image 1.
    conf: ``[N]`` float32, each head's own confidence (FM: ``sqrt(q0 q1)`` of the descriptor confidences,
      unbounded; warp: the sampler's thresholded certainty in ``[0, 1]``). RANSAC ignores it.
    source: ``[N]`` int8, :data:`FM` or :data:`WARP`.
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    conf: np.ndarray
    source: np.ndarray


def _head(kpts0, kpts1, conf, source: int, offset: float = 0.0) -> EnsembleMatches:
    kpts0 = np.asarray(kpts0, np.float32).reshape(-1, 2) + offset
    kpts1 = np.asarray(kpts1, np.float32).reshape(-1, 2) + offset
    conf = np.asarray(conf, np.float32).reshape(-1)
    return EnsembleMatches(kpts0, kpts1, conf, np.full(len(conf), source, np.int8))


def _cat(*parts: EnsembleMatches) -> EnsembleMatches:
    return EnsembleMatches(*(np.concatenate(arrays) for arrays in zip(*parts)))


def _top(m: EnsembleMatches, n: int) -> EnsembleMatches:
    """The ``n`` most confident matches (stable: ties keep their order, e.g. the warp sampling order)."""
    keep = np.sort(np.argsort(-m.conf, kind="stable")[:n])
    return EnsembleMatches(*(a[keep] for a in m))


def concat(fm, warp, fm_offset: float = 0.0) -> EnsembleMatches:
    """The official ensemble: ``[FM matches; warp samples]``.

    Args:
      fm: ``(kpts0 [M, 2], kpts1 [M, 2], conf [M])`` descriptor matches (integer pixel indices).
      warp: ``(kpts0 [K, 2], kpts1 [K, 2], conf [K])`` warp samples (pixels, centres at ``i + 0.5``).
      fm_offset: added to the descriptor keypoints (0.5 puts them on the warp's convention).
    """
    return _cat(_head(*fm, FM, fm_offset), _head(*warp, WARP))


def balanced(fm, warp, fm_min_conf: float = 1.0, warp_min_conf: float = 0.5, fm_offset: float = 0.0):
    """The paper's ensemble: filter each head by its own confidence, then keep as many of each.

    Descriptor matches with ``conf >= fm_min_conf`` (1.0 = both descriptor confidences' logits positive on
    average, ``conf = exp(.)`` in MASt3R's parametrisation) and warp samples with ``conf >= warp_min_conf``
    (with the sampler's thresholded certainty, 0.5 drops the samples whose certainty was at most its 0.05
    threshold) survive. Then ``n = min(#FM, #warp)`` of each are kept, the most confident first. When a
    head has no match left, the other one is returned alone (a balanced count of zero would discard it).

    Args: as :func:`concat`, plus the two thresholds.
    """
    f, w = _head(*fm, FM, fm_offset), _head(*warp, WARP)
    f = EnsembleMatches(*(a[f.conf >= fm_min_conf] for a in f))
    w = EnsembleMatches(*(a[w.conf >= warp_min_conf] for a in w))
    if not len(f.conf) or not len(w.conf):
        return _cat(f, w)
    n = min(len(f.conf), len(w.conf))
    return _cat(_top(f, n), _top(w, n))


ENSEMBLES = {"concat": concat, "balanced": balanced}
