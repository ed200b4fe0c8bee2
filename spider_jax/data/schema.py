"""The one batch schema every training source produces (numpy on the host, before ``put_batch``).

An *example* is a dict of numpy arrays; a *batch* stacks ``B`` examples along a new leading axis. All
examples of a batch share one image size ``H x W`` (an aspect bucket, see
:mod:`spider_jax.data.transforms`), and both views of a pair have that size.

========================  =================  =========  ===============================================
key                       shape (example)    dtype      meaning
========================  =================  =========  ===============================================
``img0``, ``img1``        ``[H, W, 3]``      float32    RGB in ``[-1, 1]`` (``(x / 255 - 0.5) / 0.5``)
``depth0``, ``depth1``    ``[H, W]``         float32    z-depth at pixel centres, 0 = unknown
``K0``, ``K1``            ``[3, 3]``         float32    intrinsics of the ``H x W`` image, **OpenCV**
                                                        convention (centre of pixel ``(i, j)`` at ``(i, j)``)
``cam2world0/1``          ``[4, 4]``         float32    camera-to-world pose (OpenCV camera axes)
``corres0``, ``corres1``  ``[N, 2]``         int32      ``(x, y)`` pixel indices of the descriptor-loss
                                                        correspondences (``N = n_corres``, 0 if unused)
``valid``                 ``[N]``            bool       True for a positive (reciprocal) correspondence
========================  =================  =========  ===============================================

Raw *records* (what a source returns before the transforms) use the same names with ``image0/1`` uint8
``[H_i, W_i, 3]`` images of any size, float64 ``K``/``cam2world`` and a ``name`` string.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

# key -> (symbolic shape, dtype); the symbols are resolved per batch by `validate`.
EXAMPLE_SPEC: dict[str, tuple[tuple[str | int, ...], type]] = {
    "img0": (("H", "W", 3), np.float32),
    "img1": (("H", "W", 3), np.float32),
    "depth0": (("H", "W"), np.float32),
    "depth1": (("H", "W"), np.float32),
    "K0": ((3, 3), np.float32),
    "K1": ((3, 3), np.float32),
    "cam2world0": ((4, 4), np.float32),
    "cam2world1": ((4, 4), np.float32),
    "corres0": (("N", 2), np.int32),
    "corres1": (("N", 2), np.int32),
    "valid": (("N",), np.bool_),
}

RECORD_KEYS = ("image0", "image1", "depth0", "depth1", "K0", "K1", "cam2world0", "cam2world1")


def validate(arrays: Mapping[str, np.ndarray], batched: bool) -> dict[str, int]:
    """Check ``arrays`` against :data:`EXAMPLE_SPEC`; returns the resolved sizes ``{'B'?, 'H', 'W', 'N'}``.

    Raises:
      ValueError: naming the first missing or extra key, or the key whose shape or dtype is wrong.
    """
    missing, extra = set(EXAMPLE_SPEC) - set(arrays), set(arrays) - set(EXAMPLE_SPEC)
    if missing or extra:
        raise ValueError(f"batch keys differ from the schema: missing {sorted(missing)}, unexpected {sorted(extra)}")
    sizes: dict[str, int] = {}
    for key, (shape, dtype) in EXAMPLE_SPEC.items():
        a = arrays[key]
        want = (("B",) if batched else ()) + shape
        if a.dtype != dtype or a.ndim != len(want):
            raise ValueError(f"{key}: expected {dtype.__name__} of rank {len(want)}, got {a.dtype} {a.shape}")
        for sym, n in zip(want, a.shape):
            if isinstance(sym, int):
                ok = n == sym
            else:
                ok = sizes.setdefault(sym, n) == n
            if not ok:
                raise ValueError(f"{key}: shape {a.shape} does not match {want} (sizes so far {sizes})")
    return sizes


def stack(examples: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack examples of one aspect bucket into a batch (the numpy twin of grain's ``batch``)."""
    return {k: np.stack([e[k] for e in examples]) for k in EXAMPLE_SPEC}
