"""Image loading and the inference resize of SPIDER (``spider/utils/image.py``).

Pixels are resized with Pillow's BICUBIC filter, exactly as the official code does (its ``Image.resize``
default for RGB images). Pillow antialiases when it shrinks (the filter support grows with the scale
factor); OpenCV's ``INTER_CUBIC`` does not, and on the reference fixtures it is off by up to ~100 grey
levels (mean ~17), ``INTER_AREA`` by ~3 on average. Keep Pillow if you want the released checkpoint's
numbers.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

PATCH_SIZE = 16


class ResizedImage(NamedTuple):
    """Output of :func:`resize_image_with_intrinsics`.

    img: ``[H, W, 3]`` float32 in ``[-1, 1]`` (``(x / 255 - 0.5) / 0.5``), NHWC without the batch axis.
    true_shape: ``[2]`` int32 ``(H, W)``.
    K: ``[3, 3]`` float64 intrinsics of the resized image, or ``None`` when none were given.
    """

    img: np.ndarray
    true_shape: np.ndarray
    K: np.ndarray | None


def load_image(image) -> np.ndarray:
    """Load an image as uint8 RGB ``[H, W, 3]``.

    Args:
      image: a path (opened with Pillow, EXIF orientation applied, converted to RGB as the official
        ``load_original_images`` does), a uint8 ``[H, W, 3]`` RGB array, or a uint8 ``[H, W]`` /
        ``[H, W, 1]`` grayscale array (replicated to three channels).

    Raises:
      FileNotFoundError: the path does not exist.
      ValueError: the file is not a readable image, or the array has the wrong dtype or channel count.
    """
    if isinstance(image, str | os.PathLike):
        if not os.path.isfile(image):
            raise FileNotFoundError(f"no image file at {os.fspath(image)!r}")
        try:
            with Image.open(image) as pil:
                return np.asarray(ImageOps.exif_transpose(pil).convert("RGB"))
        except (UnidentifiedImageError, OSError) as err:
            raise ValueError(f"cannot read {os.fspath(image)!r} as an image: {err}") from err
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image array, got dtype {arr.dtype}")
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim == 2:
        return np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"expected [H, W], [H, W, 1] or [H, W, 3] (RGB), got shape {arr.shape}")
    return arr


def normalize(img_uint8, xp=np):
    """uint8 RGB ``[..., H, W, 3]`` -> float32 in ``[-1, 1]``: ``(x / 255 - 0.5) / 0.5``, the same float32 ops
    as torchvision's ToTensor + Normalize(0.5, 0.5), so values match bit for bit. ``xp``: ``numpy`` or
    ``jax.numpy`` (the exported pass normalises inside the graph, :mod:`spider_jax.export`)."""
    return (xp.asarray(img_uint8).astype(xp.float32) / np.float32(255) - np.float32(0.5)) / np.float32(0.5)


def resized_shape(h: int, w: int, size: int, patch_size: int = PATCH_SIZE) -> tuple[int, int]:
    """``(H2, W2)``: the long side scaled to ``size``, each side rounded, then floored to ``patch_size``."""
    scale = size / max(h, w)
    h_new, w_new = int(round(h * scale)), int(round(w * scale))
    return max(h_new // patch_size, 1) * patch_size, max(w_new // patch_size, 1) * patch_size


def resize_image_with_intrinsics(img_uint8, size: int, K=None) -> ResizedImage:
    """Resize for inference and normalize, as ``spider/utils/image.py: resize_image_with_intrinsics``.

    The image is squashed anisotropically to :func:`resized_shape` (no crop) with Pillow BICUBIC, so it
    may be up-scaled (ScanNet 640x480 -> 1600x1200 at ``size=1600``). ``K`` (pixel units, OpenCV or
    +0.5-centred, either way) is scaled per axis: ``fx, cx`` by ``W2 / W1`` and ``fy, cy`` by ``H2 / H1``.

    Args:
      img_uint8: ``[H1, W1, 3]`` uint8 RGB (see :func:`load_image`).
      size: target length of the long side before flooring, e.g. 512 or 1600.
      K: optional ``[3, 3]`` intrinsics of the original image.
    """
    img_uint8 = load_image(img_uint8)
    h1, w1 = img_uint8.shape[:2]
    h2, w2 = resized_shape(h1, w1, size)
    resized = Image.fromarray(img_uint8).resize((w2, h2), Image.Resampling.BICUBIC)
    img = normalize(np.asarray(resized))
    K_new = None
    if K is not None:
        K_new = np.array(K, dtype=np.float64, copy=True)
        K_new[0, [0, 2]] *= w2 / w1
        K_new[1, [1, 2]] *= h2 / h1
    return ResizedImage(img, np.array([h2, w2], dtype=np.int32), K_new)
