"""Uploads of the web app: size limits, image checks, zip archives and per-request temporary folders.

Every check raises :class:`UploadError` with a message for the page (never a traceback). An image is
accepted when Pillow decodes it completely (a truncated JPEG fails here, not inside the model); a zip
archive is read member by member, without extracting paths from it (members are renamed to plain file
names) and with its uncompressed size bounded by the same limit as the upload.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import zipfile

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from spider_jax.sfm.images import IMAGE_EXTENSIONS

MB = 2**20


class AppError(ValueError):
    """A request the app cannot serve; the message is shown in the page."""


class UploadError(AppError):
    """An upload the app refuses."""


def _name(path) -> str:
    return os.path.basename(os.fspath(path))


def check_sizes(paths, max_bytes: int) -> None:
    """Refuse uploads whose total size passes ``max_bytes``."""
    total = sum(os.path.getsize(p) for p in paths)
    if total > max_bytes:
        raise UploadError(f"the upload is {total / MB:.1f} MB; the limit is {max_bytes / MB:.0f} MB (--max-upload-mb)")


def decode_image(path, label: str | None = None) -> np.ndarray:
    """The uint8 RGB ``[H, W, 3]`` pixels of the image file ``path`` (EXIF orientation applied), decoded in
    full; ``label`` names it in the message (default: its file name)."""
    label = label or _name(path)
    try:
        with Image.open(path) as pil:
            pil.load()  # decodes everything: a truncated file raises here
            rgb = np.asarray(ImageOps.exif_transpose(pil).convert("RGB"))
    except UnidentifiedImageError:
        raise UploadError(f"{label} is not an image (no format Pillow reads)") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise UploadError(f"{label} is damaged or truncated and cannot be decoded ({e})") from None
    except Image.DecompressionBombError as e:
        raise UploadError(f"{label} is too large to decode ({e})") from None
    if min(rgb.shape[:2]) < 16:
        raise UploadError(f"{label} is {rgb.shape[1]}x{rgb.shape[0]} pixels; at least 16x16 are needed")
    return rgb


@contextlib.contextmanager
def request_dir(root, prefix: str = "request-"):
    """A fresh folder under ``root`` for one request, removed with everything in it on exit."""
    os.makedirs(root, exist_ok=True)
    path = tempfile.mkdtemp(prefix=prefix, dir=root)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _is_image_name(name: str) -> bool:
    base = os.path.basename(name)
    return base.lower().endswith(IMAGE_EXTENSIONS) and not base.startswith(".")


def _unique(name: str, taken: set) -> str:
    stem, ext = os.path.splitext(name)
    out, k = name, 1
    while out.lower() in taken:
        out, k = f"{stem}_{k}{ext}", k + 1
    taken.add(out.lower())
    return out


def _extract_zip(path, dest: str, max_bytes: int, taken: set) -> list[str]:
    """The image members of the zip ``path`` written into ``dest`` under plain, unique file names."""
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise UploadError(f"{_name(path)} is not a readable zip archive ({e})") from None
    out = []
    with archive:
        members = [m for m in archive.infolist() if not m.is_dir() and _is_image_name(m.filename)]
        if sum(m.file_size for m in members) > max_bytes:
            raise UploadError(f"{_name(path)} holds more than {max_bytes / MB:.0f} MB of images (--max-upload-mb)")
        for m in members:
            target = os.path.join(dest, _unique(os.path.basename(m.filename), taken))
            try:
                with archive.open(m) as src, open(target, "wb") as dst:
                    shutil.copyfileobj(src, dst)
            except (zipfile.BadZipFile, OSError, EOFError) as e:
                raise UploadError(f"{_name(path)}: cannot read {m.filename} ({e})") from None
            out.append(target)
    return out


# size: the uploads, their destination and the three limits that apply to them
def collect_images(paths, dest: str, max_bytes: int, min_images: int = 2, max_images: int = 100) -> list[str]:
    """Copy the uploaded images (files, and the images inside ``.zip`` files) into ``dest``, each checked by
    :func:`decode_image`; returns their paths. Raises :class:`UploadError` for a bad file, fewer than
    ``min_images`` or more than ``max_images`` images, or more than ``max_bytes`` in all."""
    paths = [os.fspath(p) for p in paths or []]
    check_sizes(paths, max_bytes)
    os.makedirs(dest, exist_ok=True)
    taken: set = set()
    images = []
    for p in paths:
        if p.lower().endswith(".zip"):
            images += _extract_zip(p, dest, max_bytes, taken)
        elif _is_image_name(p):
            target = os.path.join(dest, _unique(_name(p), taken))
            shutil.copyfile(p, target)
            images.append(target)
        else:
            exts = ", ".join(IMAGE_EXTENSIONS)
            raise UploadError(f"{_name(p)}: not an image file name ({exts}) nor a .zip of images")
    if len(images) < min_images:
        raise UploadError(f"calibration needs at least {min_images} images; got {len(images)}")
    if len(images) > max_images:
        raise UploadError(f"{len(images)} images; this app calibrates at most {max_images} (--max-images)")
    for p in images:
        decode_image(p)
    return images
