"""The input folder: list, read and check the images before any work starts."""

from __future__ import annotations

import hashlib
import os
from typing import NamedTuple

from PIL import Image, UnidentifiedImageError

from spider_jax.sfm import CalibrationError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


class ImageInfo(NamedTuple):
    """One input image: ``name`` (path relative to the folder, COLMAP's image name), ``path``, size, and
    ``digest``, the BLAKE2b of the file's bytes (:func:`file_digest`; ``""``: not known), which keys the
    match cache's entries by contents."""

    name: str
    path: str
    width: int
    height: int
    digest: str = ""


def file_digest(path, chunk: int = 1 << 20) -> str:
    """The BLAKE2b (128-bit, hex) of a file's bytes, read in ``chunk``-byte blocks."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def list_images(image_dir) -> list[ImageInfo]:
    """Every image under ``image_dir`` (recursively, sorted by name), each opened and checked.

    Raises:
      CalibrationError: the folder is missing or holds no image; an image cannot be read, has an EXIF
        orientation other than upright (COLMAP reads the stored pixels, the matcher would rotate them),
        or is a byte-identical duplicate of another (a zero-baseline pair that breaks the mapper).
    """
    if not os.path.isdir(image_dir):
        raise CalibrationError(f"{image_dir}: not a directory of images")
    names = []
    for root, dirs, files in os.walk(image_dir):
        dirs.sort()
        for f in files:
            if f.lower().endswith(IMAGE_EXTENSIONS) and not f.startswith("."):
                names.append(os.path.relpath(os.path.join(root, f), image_dir).replace(os.sep, "/"))
    names.sort()
    if not names:
        raise CalibrationError(f"{image_dir}: no images (looked for {', '.join(IMAGE_EXTENSIONS)})")
    if len(names) < 2:
        raise CalibrationError(f"{image_dir}: one image ({names[0]}); calibration needs at least two")
    infos, digests, problems = [], {}, []
    for name in names:
        path = os.path.join(image_dir, name)
        try:
            with Image.open(path) as im:
                im.load()
                width, height = im.size
                orientation = im.getexif().get(0x0112, 1)
        except (UnidentifiedImageError, OSError, ValueError) as e:
            problems.append(f"{name}: cannot be read as an image ({e})")
            continue
        if orientation not in (1, None):
            problems.append(f"{name}: EXIF orientation {orientation}; save it upright (e.g. exiftran -ai) first")
        digest = file_digest(path)  # once per run: the duplicate check and the match cache's key
        if digest in digests:
            problems.append(f"{name}: identical to {digests[digest]} (remove one of the duplicates)")
        digests.setdefault(digest, name)
        infos.append(ImageInfo(name, path, width, height, digest))
    if problems:
        more = f" (and {len(problems) - 10} more)" if len(problems) > 10 else ""
        raise CalibrationError(f"{image_dir}: bad input images:\n  " + "\n  ".join(problems[:10]) + more)
    return infos
