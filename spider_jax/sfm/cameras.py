"""Which images share a camera (``calibrate.py --camera-mode``), decided before COLMAP imports them.

``auto`` (the default) groups images the way COLMAP's ``CameraMode.AUTO`` does when they carry EXIF
(the same make, model, focal length and image size), and treats images *without* an EXIF focal length
as one camera per folder and image size (COLMAP's AUTO gives each of them a camera of its own: dozens
of free focal lengths where one is true, which costs accuracy on a video or a phone's burst). Other
modes: ``single`` (one camera for every image; needs one image size), ``per-folder`` (one per folder and
image size) and ``per-image``. Known per-image intrinsics (``intrinsics``) split groups whose images
were given different ones.
"""

from __future__ import annotations

import posixpath

import numpy as np
from PIL import Image

from spider_jax.sfm import CalibrationError

CAMERA_MODES = ("auto", "single", "per-folder", "per-image")
_MAKE, _MODEL, _EXIF_IFD, _FOCAL, _FOCAL35 = 0x010F, 0x0110, 0x8769, 0x920A, 0xA405


def exif_camera(path) -> tuple[str, str, float | None, float | None]:
    """``(make, model, focal length mm, focal length in 35 mm film)`` from ``path``'s EXIF ('' / None)."""
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(_EXIF_IFD)
    except OSError:
        return "", "", None, None

    def num(v):
        try:
            return round(float(v), 3) if v is not None and float(v) > 0 else None
        except (TypeError, ValueError, ZeroDivisionError):
            return None

    text = lambda v: str(v).strip("\x00 ") if v is not None else ""  # noqa: E731
    return text(exif.get(_MAKE)), text(exif.get(_MODEL)), num(sub.get(_FOCAL)), num(sub.get(_FOCAL35))


def camera_groups(images, mode: str = "auto", intrinsics=None) -> list[tuple[dict, list[str]]]:
    """``[(key, [image names])]``: the images of each camera, in the order of their first image.

    ``key`` says why they share it (JSON-able): ``{"exif": [make, model, focal_mm, focal_35mm], "size":
    [w, h]}`` or ``{"folder": f, "size": [w, h]}`` (auto, per-folder), ``{"size": [w, h]}`` (single),
    ``{"image": name}`` (per-image).
    """
    if mode not in CAMERA_MODES:
        raise CalibrationError(f"--camera-mode {mode!r}: use one of {CAMERA_MODES}")
    groups: dict = {}
    for im in images:
        size = [im.width, im.height]
        if mode == "per-image":
            key = {"image": im.name}
        elif mode == "single":
            key = {"size": size}
        else:
            folder = posixpath.dirname(im.name)
            make, model, focal, focal35 = exif_camera(im.path) if mode == "auto" else ("", "", None, None)
            if focal or focal35:
                key = {"exif": [make, model, focal, focal35], "size": size}
            else:
                key = {"folder": folder, "size": size} | ({"exif": [make, model, None, None]} if make or model else {})
        if intrinsics and im.name in intrinsics and mode in ("auto", "per-folder"):
            key = key | {"K": [round(float(v), 6) for v in np.ravel(intrinsics[im.name])]}
        groups.setdefault(repr(sorted(key.items())), (key, []))[1].append(im.name)
    out = list(groups.values())
    if mode == "single" and len(out) > 1:
        sizes = sorted({f"{k['size'][0]}x{k['size'][1]}" for k, _ in out})
        raise CalibrationError(f"--camera-mode single: the images have {len(sizes)} sizes ({', '.join(sizes)}); "
                               "one camera needs one size (use --camera-mode auto or per-folder)")  # fmt: skip
    return out
