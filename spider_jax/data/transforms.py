"""Per-example training transforms (numpy, host side): aspect buckets, portrait handling, crops, jitter.

Geometry follows dust3r's ``BaseStereoViewDataset._crop_resize_if_necessary`` with the intrinsics kept exact:

1. **Bucket.** Every batch has one target size ``(h, w)``: a landscape resolution from the config
   (MASt3R's 512x384, 512x336, 512x288, 512x256 and 512x160 (w x h), i.e. ``(384, 512), (336, 512), ...``
   as ``(h, w)``), or its transpose for a
   *portrait batch* (probability ``p_portrait``). Both views of every pair in the batch get that size,
   so a batch is rectangular and the model runs on images in their real orientation.
2. **Portrait handling.** A view whose orientation disagrees with its batch's is rotated by +-90 degrees
   (a camera roll: the image, depth, ``K`` and ``cam2world`` are updated exactly; no mirror image).
3. **Crop around the principal point** (the largest window centred on it), **resize** to cover the
   target (Lanczos when shrinking, bicubic when enlarging; depth nearest-exact) and **crop** the target
   window centred on the principal point.
4. **Colour jitter** (torchvision ``ColorJitter(b, c, s, h)``: random factors, random order), then
   normalisation to ``[-1, 1]``.

Intrinsics use the OpenCV convention (centre of pixel ``(i, j)`` at ``(i, j)``): resizing an axis by
``s`` maps ``c -> (c + 0.5) s - 0.5`` and ``f -> f s``; cropping at ``x0`` maps ``cx -> cx - x0``.
Batch symmetrisation (every pair ``(0, 1)`` also trained as ``(1, 0)``) happens inside the train step, where
each image is encoded once for both orders (:mod:`spider_jax.train.step`).
"""

from __future__ import annotations

import cv2
import numpy as np
from PIL import Image

from spider_jax.geometry.gt import gt_correspondences

# The camera-frame rotation of one counter-clockwise image rotation: (x', y', z') = (y, -x, z).
_ROT90_CAM = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def is_portrait(h: int, w: int) -> bool:
    return h > w


def rotate90(image, depth, K, cam2world):
    """Rotate a view by 90 degrees counter-clockwise (``np.rot90``), keeping the geometry exact.

    Pixel ``(u, v)`` of the ``H x W`` view moves to ``(v, W - 1 - u)``, which is the camera rolled by
    -90 degrees about its optical axis: ``K' = [[fy, 0, cy], [0, fx, W - 1 - cx]]`` and
    ``cam2world' = cam2world @ diag(R^T, 1)`` with ``R`` = :data:`_ROT90_CAM`.

    Args:
      image ``[H, W, 3]``, depth ``[H, W]``, K ``[3, 3]`` (zero skew), cam2world ``[4, 4]``.

    Returns:
      ``(image [W, H, 3], depth [W, H], K, cam2world)``.
    """
    if abs(K[0, 1]) > 1e-6 * abs(K[0, 0]):
        raise ValueError(f"rotate90 needs zero-skew intrinsics, got K[0, 1] = {K[0, 1]}")
    W = depth.shape[1]
    K_rot = np.array([[K[1, 1], 0.0, K[1, 2]], [0.0, K[0, 0], W - 1 - K[0, 2]], [0.0, 0.0, 1.0]])
    T_rot = cam2world.copy()
    T_rot[:3, :3] = cam2world[:3, :3] @ _ROT90_CAM.T
    return np.ascontiguousarray(np.rot90(image)), np.ascontiguousarray(np.rot90(depth)), K_rot, T_rot


def _crop(image, depth, K, x0, y0, w, h):
    K = K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return image[y0 : y0 + h, x0 : x0 + w], depth[y0 : y0 + h, x0 : x0 + w], K


def _resize(image, depth, K, h, w):
    """Resize to exactly ``h x w``; ``K`` follows the pixel-centre mapping of each axis."""
    H, W = depth.shape
    sx, sy = w / W, h / H
    resample = Image.Resampling.LANCZOS if sx * sy < 1 else Image.Resampling.BICUBIC
    image = np.asarray(Image.fromarray(image).resize((w, h), resample))
    depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
    K = K.copy()
    K[0, :] *= sx
    K[1, :] *= sy
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    return image, depth, K


def _centred_start(c: float, size: int, total: int) -> int:
    """Start of a ``size``-pixel window centred on coordinate ``c``, clipped to ``[0, total - size]``."""
    return int(np.clip(round(c + 0.5 - size / 2), 0, total - size))


def crop_resize(image, depth, K, size_hw):
    """Principal-point crop, covering resize and exact crop to ``size_hw = (h, w)`` (steps 3 above).

    Returns:
      ``(image [h, w, 3] uint8, depth [h, w] float32, K [3, 3])``.
    """
    h, w = size_hw
    H, W = depth.shape
    mx = min(K[0, 2] + 0.5, W - 0.5 - K[0, 2])
    my = min(K[1, 2] + 0.5, H - 0.5 - K[1, 2])
    if mx < 1 or my < 1:
        raise ValueError(f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is outside the {W}x{H} image")
    wc, hc = max(1, int(2 * mx)), max(1, int(2 * my))
    image, depth, K = _crop(image, depth, K, _centred_start(K[0, 2], wc, W), _centred_start(K[1, 2], hc, H), wc, hc)
    scale = max(w / wc, h / hc)
    Wr, Hr = max(w, round(wc * scale)), max(h, round(hc * scale))
    image, depth, K = _resize(image, depth, K, Hr, Wr)
    x0, y0 = _centred_start(K[0, 2], w, Wr), _centred_start(K[1, 2], h, Hr)
    return _crop(image, depth, K, x0, y0, w, h)


def color_jitter(image, rng, strength):
    """torchvision ``ColorJitter(brightness, contrast, saturation, hue)`` on ``[H, W, 3]`` uint8 RGB.

    Factors are drawn from ``[1 - s, 1 + s]`` (hue shift from ``[-h, h]`` turns) and applied in a random
    order, clipping to the valid range after each. Returns float32 RGB in ``[0, 1]``.
    """
    b, c, s, hue = strength
    img = image.astype(np.float32) / 255.0
    luma = np.array([0.299, 0.587, 0.114], np.float32)
    for op in rng.permutation(4):
        if op == 0 and b:
            img = img * rng.uniform(1 - b, 1 + b)
        elif op == 1 and c:
            img = (img - np.mean(img @ luma)) * rng.uniform(1 - c, 1 + c) + np.mean(img @ luma)
        elif op == 2 and s:
            grey = (img @ luma)[..., None]
            img = (img - grey) * rng.uniform(1 - s, 1 + s) + grey
        elif op == 3 and hue:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float32: H in [0, 360)
            hsv[..., 0] = (hsv[..., 0] + 360.0 * rng.uniform(-hue, hue)) % 360.0
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        img = np.clip(img, 0.0, 1.0)
    return img.astype(np.float32)


def choose_bucket(rng, resolutions, p_portrait: float) -> tuple[int, int]:
    """``(h, w)`` of one batch: a landscape ``(h, w)`` resolution, transposed with probability ``p_portrait``."""
    h, w = resolutions[rng.integers(len(resolutions))]
    return (w, h) if rng.random() < p_portrait else (h, w)


def prepare_view(record, view: str, size_hw, rng, jitter):
    """One view of a raw record (:mod:`spider_jax.data.schema`) → ``(img, depth, K, cam2world)``."""
    image, depth = record["image" + view], record["depth" + view].astype(np.float32)
    K, T = np.asarray(record["K" + view], np.float64), np.asarray(record["cam2world" + view], np.float64)
    if image.shape[:2] != depth.shape:
        raise ValueError(f"view {view}: image {image.shape[:2]} and depth {depth.shape} sizes differ")
    if is_portrait(*depth.shape) != is_portrait(*size_hw) and depth.shape[0] != depth.shape[1]:
        for _ in range(1 if rng.random() < 0.5 else 3):
            image, depth, K, T = rotate90(image, depth, K, T)
    image, depth, K = crop_resize(image, depth, K, size_hw)
    img = color_jitter(image, rng, jitter) if any(jitter) else image.astype(np.float32) / 255.0
    return (img - 0.5) / 0.5, depth, K, T


def make_example(record, size_hw, rng, jitter=(0.0, 0.0, 0.0, 0.0), n_corres: int = 0):
    """A raw record → one example of the batch schema at ``size_hw = (h, w)``."""
    out = {}
    for view in ("0", "1"):
        img, depth, K, T = prepare_view(record, view, size_hw, rng, jitter)
        out.update({f"img{view}": img, f"depth{view}": depth, f"K{view}": K, f"cam2world{view}": T})
    if n_corres:
        c0, c1, valid = gt_correspondences(
            out["depth0"], out["depth1"], out["cam2world0"], out["cam2world1"], out["K0"], out["K1"], rng, n_corres
        )
    else:
        c0, c1, valid = np.zeros((0, 2), np.int32), np.zeros((0, 2), np.int32), np.zeros((0,), bool)
    out.update(corres0=c0, corres1=c1, valid=valid)
    return {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in out.items()}
