"""Random-access grain sources of raw two-view records (see :mod:`spider_jax.data.schema`).

Three sources, each with a stable ``__repr__`` (it is saved with the data-iterator state, so a resumed run
refuses a different pipeline):

* :class:`SyntheticPairs` — ray-cast scenes from :mod:`spider_jax.data.synthetic`, record ``i`` identical
  on every call; optional in-memory cache (tiny CPU runs revisit a few scenes many times).
* :class:`MegaDepthPairs` — MegaDepth / Aerial-MegaDepth in dust3r's preprocessed layout (as
  ``dust3r/datasets/megadepth.py`` reads it)::

      ROOT/{index}.npz          scenes [S] str ("scene subscene" -> ROOT/scene/subscene), images [I] str,
                                pairs [P] rows (scene_id, im1_id, im2_id, score) (structured or [P, 4])
      ROOT/scene/subscene/{image}.jpg   (.jpeg / .png accepted)
      ROOT/scene/subscene/{image}.exr   depth (.npy / .png accepted, see below)
      ROOT/scene/subscene/{image}.npz   intrinsics [3, 3] (OpenCV), cam2world [4, 4]

  MegaDepth's index is ``all_metadata.npz`` (train = every scene but 0015 and 0022, the MegaDepth-1500
  test scenes); Aerial-MegaDepth's are ``aerial_megadepth_train_part{1,2}.npz`` / ``aerial_megadepth_val.npz``.

* :class:`GenericPairs` — the layout for your own data::

      ROOT/pairs.txt            one pair per line: "<image 0> <image 1>", paths relative to ROOT
                                (blank lines and lines starting with '#' are ignored)
      ROOT/<dir>/<stem>.<ext>   the image (any format Pillow/OpenCV reads)
      ROOT/<dir>/<stem>.npz     camera: intrinsics [3, 3] float (OpenCV convention: centre of pixel (i, j)
                                at (i, j), at the stored image size), cam2world [4, 4] (x right, y down,
                                z forward), optional depth_scale (for .png depth, default 0.001 = mm)
      ROOT/<dir>/<stem>.npy     z-depth [H, W] float at pixel centres, 0 = unknown; or <stem>.exr
                                (float, first channel), or <stem>.png (uint16, times depth_scale; then the
                                image must not be a .png itself)

Depth files: ``.npy`` and ``.png`` always work; ``.exr`` needs the ``openexr`` package (or an OpenCV build
with OpenEXR). :func:`read_depth` also reads COLMAP's MVS depth maps (``*.geometric.bin`` /
``*.photometric.bin``, :func:`spider_jax.io.read_colmap_array`), which
:mod:`spider_jax.data.from_colmap` converts into this layout. A missing or corrupt file raises
:class:`SampleError` naming the path; the pipeline skips the pair or stops, as configured.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from spider_jax.data.synthetic import make_pair
from spider_jax.io import load_arrays, read_colmap_array

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
DEPTH_EXTS = (".exr", ".npy", ".png")


class SampleError(Exception):
    """A record that cannot be loaded; ``path`` names the offending file."""

    def __init__(self, path: str, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = path


# ----------------------------------------------------------------------------------------------------------
# File readers
# ----------------------------------------------------------------------------------------------------------


def read_image(path: str) -> np.ndarray:
    """uint8 RGB ``[H, W, 3]``; :class:`SampleError` when missing or undecodable."""
    if not os.path.isfile(path):
        raise SampleError(path, "image file is missing")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise SampleError(path, "image file is corrupt or not an image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _read_exr(path: str) -> np.ndarray:
    try:
        import OpenEXR
    except ImportError:
        depth = cv2.imread(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_GRAYSCALE)
        if depth is None:
            raise SampleError(path, "cannot read EXR depth: install `openexr` (this OpenCV has no EXR codec)") from None
        return depth
    with OpenEXR.File(path) as f:
        pixels = next(iter(f.channels().values())).pixels
    return pixels[..., 0] if pixels.ndim == 3 else pixels


def read_depth(path: str, depth_scale: float = 1e-3) -> np.ndarray:
    """float32 z-depth ``[H, W]`` from ``.exr`` / ``.npy`` / ``.png`` (uint16 x ``depth_scale``) / COLMAP ``.bin``."""
    if not os.path.isfile(path):
        raise SampleError(path, "depth file is missing")
    try:
        if path.endswith(".npy"):
            depth = np.load(path)
        elif path.endswith(".png"):
            raw = cv2.imread(path, cv2.IMREAD_ANYDEPTH)
            depth = None if raw is None else raw.astype(np.float32) * depth_scale
        elif path.endswith(".bin"):
            depth = read_colmap_array(path)
        else:
            depth = _read_exr(path)
    except (OSError, ValueError) as err:  # FileFormatError is a ValueError
        raise SampleError(path, f"depth file is corrupt: {err}") from err
    if depth is None or depth.ndim != 2:
        raise SampleError(path, "depth file is corrupt or not a single-channel map")
    return np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)


def read_camera(path: str) -> tuple[np.ndarray, np.ndarray, float]:
    """``(intrinsics [3, 3], cam2world [4, 4], depth_scale)`` from a camera ``.npz``."""
    if not os.path.isfile(path):
        raise SampleError(path, "camera file is missing")
    try:
        with np.load(path) as cam:
            K, T = np.asarray(cam["intrinsics"], np.float64), np.asarray(cam["cam2world"], np.float64)
            scale = float(cam["depth_scale"]) if "depth_scale" in cam.files else 1e-3
    except (OSError, ValueError, KeyError) as err:
        raise SampleError(path, f"camera file is corrupt or lacks intrinsics/cam2world: {err}") from err
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise SampleError(path, f"intrinsics {K.shape} / cam2world {T.shape} should be 3x3 / 4x4")
    return K, T, scale


def _first_existing(stem: str, exts, what: str) -> str:
    for ext in exts:
        if os.path.isfile(stem + ext):
            return stem + ext
    raise SampleError(stem + "{" + ",".join(exts) + "}", f"{what} file is missing")


def load_view(image_path: str, stem: str) -> dict:
    """One view: image at ``image_path``; depth and camera at ``stem + ext``."""
    K, T, scale = read_camera(stem + ".npz")
    image = read_image(image_path)
    depth_path = _first_existing(stem, DEPTH_EXTS, "depth")
    depth = read_depth(depth_path, scale)
    if depth.shape != image.shape[:2]:
        raise SampleError(depth_path, f"depth {depth.shape} and image {image.shape[:2]} sizes differ")
    return {"image": image, "depth": depth, "K": K, "cam2world": T}


def _record(view0: dict, view1: dict, name: str) -> dict:
    rec = {f"{k}{i}": v[k] for i, v in (("0", view0), ("1", view1)) for k in ("image", "depth", "K", "cam2world")}
    rec["name"] = name
    return rec


# ----------------------------------------------------------------------------------------------------------
# Sources
# ----------------------------------------------------------------------------------------------------------


_RENDERED: dict[tuple, dict] = {}  # process-wide cache of SyntheticPairs(cache=True) records


class SyntheticPairs:
    """``length`` synthetic ray-cast pairs rendered at ``H x W``; record ``i`` is ``make_pair(i, H, W, seed)``.

    ``cache=True`` keeps every rendered record in memory for the life of the process (shared by all
    sources with the same arguments); use it for small ``length`` at small sizes.
    """

    def __init__(self, length: int, seed: int = 0, H: int = 384, W: int = 512, cache: bool = False):
        self.length, self.seed, self.H, self.W, self.cache = length, seed, H, W, cache

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        key = (self.seed, self.H, self.W, int(index) % self.length)
        if key in _RENDERED:
            return _RENDERED[key]
        p = make_pair(key[3], self.H, self.W, self.seed)
        views = [{k: p[k + v] for k in ("image", "depth", "K", "cam2world")} for v in ("0", "1")]
        rec = _record(*views, name=f"synthetic/{self.seed}/{key[3]}")
        if self.cache:
            _RENDERED[key] = rec
        return rec

    def __repr__(self) -> str:
        return f"SyntheticPairs(length={self.length}, seed={self.seed}, H={self.H}, W={self.W})"


class MegaDepthPairs:
    """MegaDepth / Aerial-MegaDepth pairs in dust3r's preprocessed layout (module docstring).

    ``exclude_scenes`` drops pairs whose scene name starts with any of the prefixes; ``min_score`` drops
    pairs with a lower overlap score.
    """

    def __init__(self, root: str, index: str = "all_metadata.npz", exclude_scenes=("0015", "0022"), min_score=0.0):
        self.root, self.index = root, index
        self.exclude_scenes, self.min_score = tuple(exclude_scenes), float(min_score)
        path = os.path.join(root, index)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"pair index {path} not found (expected dust3r's preprocessed layout)")
        # allow-listed: an index file cannot run code; dust3r's zip .npz (Aerial-MegaDepth's may hold object arrays)
        data = load_arrays(path)
        self.scenes, self.images, pairs = data["scenes"], data["images"], data["pairs"]
        if pairs.dtype.names:
            pairs = np.stack([pairs[n].astype(np.float64) for n in pairs.dtype.names[:4]], -1)
        pairs = np.asarray(pairs, np.float64).reshape(-1, 4)
        keep = pairs[:, 3] >= self.min_score
        if self.exclude_scenes:
            bad = np.array([str(s).startswith(self.exclude_scenes) for s in self.scenes])
            keep &= ~bad[pairs[:, 0].astype(np.int64)]
        self.pairs = pairs[keep]

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        scene_id, im0, im1, _ = self.pairs[int(index)]
        scene_dir = os.path.join(self.root, *str(self.scenes[int(scene_id)]).split())
        views = []
        for im in (im0, im1):
            stem = os.path.join(scene_dir, str(self.images[int(im)]))
            views.append(load_view(_first_existing(stem, IMAGE_EXTS, "image"), stem))
        return _record(*views, name=os.path.relpath(scene_dir, self.root) + f"/{int(im0)}-{int(im1)}")

    def __repr__(self) -> str:
        return (
            f"MegaDepthPairs(root={self.root!r}, index={self.index!r}, exclude_scenes={self.exclude_scenes}, "
            f"min_score={self.min_score}, pairs={len(self)})"
        )


class GenericPairs:
    """Pairs listed in ``ROOT/pairs.txt`` of the generic layout (module docstring)."""

    def __init__(self, root: str, pairs_file: str = "pairs.txt"):
        self.root, self.pairs_file = root, pairs_file
        path = os.path.join(root, pairs_file)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"pair list {path} not found (see spider_jax.data.sources for the layout)")
        self.pairs = []
        with open(path) as f:
            for n, line in enumerate(f, 1):
                line = line.strip()
                if not line or line.startswith("#"):
                    continue
                parts = line.split()
                if len(parts) != 2:
                    raise ValueError(f"{path}:{n}: expected '<image 0> <image 1>', got {line!r}")
                self.pairs.append(tuple(parts))

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        names = self.pairs[int(index)]
        paths = [os.path.join(self.root, p) for p in names]
        views = [load_view(p, os.path.splitext(p)[0]) for p in paths]
        return _record(*views, name=" ".join(names))

    def __repr__(self) -> str:
        return f"GenericPairs(root={self.root!r}, pairs_file={self.pairs_file!r}, pairs={len(self)})"
