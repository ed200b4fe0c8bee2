"""Synthetic multi-view scenes with exact ground truth, and an oracle dense matcher fed by the true warp.

The scene is :func:`spider_jax.data.synthetic.make_scene` (a textured room with boxes and a poster); the
cameras stand on an arc around a point between the boxes and look at it, so every view overlaps every
other one. :func:`write_scene` writes the images and the true model in COLMAP's text format (what
``calibrate.py --gt`` reads); :class:`OracleMatcher` gives, for any pair, dense matches computed from the
depth maps and poses with :func:`spider_jax.geometry.gt.get_gt_warp` -- the interface of the SPIDER
matcher (:class:`spider_jax.api.Matches`, pixels with centres at ``i + 0.5``), without a network.

:func:`write_corridor_scene` is a long capture instead: a walk down a textured corridor whose views
overlap only their neighbours, rendered a view at a time and read back lazily (:class:`LazyStack`), so
that a 1,000-view scene and its oracle take no more memory than a 10-view one (``bench/calibrate_scale.py``).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from spider_jax.api import Matches
from spider_jax.data.synthetic import look_at, make_scene, render
from spider_jax.geometry.gt import get_gt_warp


class MultiViewScene(NamedTuple):
    """``n`` views: ``images [n, H, W, 3]`` uint8, ``depths [n, H, W]`` float32 (0 = miss), ``K [3, 3]``
    (OpenCV convention, shared), ``cam2world [n, 4, 4]`` and the image file ``names``."""

    images: np.ndarray
    depths: np.ndarray
    K: np.ndarray
    cam2world: np.ndarray
    names: list


def make_multiview_scene(n_views=8, H=96, W=128, seed=0, arc_deg=70.0, radius=4.5, supersample=3):
    """``n_views`` cameras on a horizontal arc of ``arc_deg`` degrees around the room's centre."""
    rng = np.random.default_rng([seed, 1013])
    quads = make_scene(rng)
    target = np.array([0.0, 0.3, 6.5])
    f = 0.9 * W
    K = np.array([[f, 0.0, W / 2 - 0.5], [0.0, f, H / 2 - 0.5], [0.0, 0.0, 1.0]])
    poses, images, depths = [], [], []
    for k, theta in enumerate(np.deg2rad(np.linspace(-arc_deg / 2, arc_deg / 2, n_views))):
        eye = (
            target
            + radius * np.array([np.sin(theta), 0.0, -np.cos(theta)])
            + np.array([0.0, -0.6 - 0.15 * (k % 3), 0.0])
        )
        T = look_at(eye, target + rng.uniform(-0.3, 0.3, 3), np.deg2rad(rng.uniform(-5, 5)))
        image, depth = render(quads, K, T, H, W, supersample)
        poses.append(T)
        images.append(image)
        depths.append(depth)
    names = [f"view_{k:03d}.png" for k in range(n_views)]
    return MultiViewScene(np.stack(images), np.stack(depths), K, np.stack(poses), names)


def colmap_params(K) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of COLMAP's PINHOLE model from an OpenCV ``K`` (COLMAP: pixel centres at +0.5)."""
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2] + 0.5), float(K[1, 2] + 0.5)


def _quat_wxyz(R) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix (Shepperd's method)."""
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def write_colmap_text_model(model_dir, names, cam2world, K, H, W) -> str:
    """A COLMAP text model (one PINHOLE camera, world-to-camera poses, no points) in ``model_dir``."""
    os.makedirs(model_dir, exist_ok=True)
    fx, fy, cx, cy = colmap_params(K)
    with open(os.path.join(model_dir, "cameras.txt"), "w") as f:
        f.write(f"# Camera list\n1 PINHOLE {W} {H} {fx!r} {fy!r} {cx!r} {cy!r}\n")
    with open(os.path.join(model_dir, "images.txt"), "w") as f:
        f.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for k, (name, T) in enumerate(zip(names, cam2world)):
            w2c = np.linalg.inv(T)
            q, t = _quat_wxyz(w2c[:3, :3]), w2c[:3, 3]
            f.write(f"{k + 1} {' '.join(repr(float(v)) for v in (*q, *t))} 1 {name}\n\n")
    open(os.path.join(model_dir, "points3D.txt"), "w").close()
    return str(model_dir)


def write_scene(scene: MultiViewScene, image_dir, gt_dir=None) -> list[str]:
    """Write the views as PNGs into ``image_dir`` (and the true model into ``gt_dir``); returns the paths."""
    from PIL import Image

    os.makedirs(image_dir, exist_ok=True)
    paths = []
    for name, image in zip(scene.names, scene.images):
        path = os.path.join(image_dir, name)
        Image.fromarray(image).save(path)
        paths.append(path)
    if gt_dir is not None:
        H, W = scene.images.shape[1:3]
        write_colmap_text_model(gt_dir, scene.names, scene.cam2world, scene.K, H, W)
    return paths


class OracleMatcher:
    """Dense matches from the true warp, with the pair-matcher interface (``match_pairs(pairs, keys)``).

    For a pair, every ``stride``-th pixel centre of image 0 with a valid, depth-consistent warp becomes a
    match into image 1, exactly as a dense matcher's warp would; ``noise_px`` adds Gaussian noise to
    image 1's side and ``keep < 1`` keeps that random fraction of the matches (SPIDER samples ~2.5 % of a
    512x384 warp). ``conf`` is 1. Pairs are looked up by the file names of their images.
    """

    name = "oracle"

    def __init__(self, scene: MultiViewScene, stride: int = 1, noise_px: float = 0.0, keep: float = 1.0, seed=0):
        self.scene, self.stride, self.noise_px, self.keep = scene, stride, noise_px, keep
        self.index = {n: i for i, n in enumerate(scene.names)}
        self.rng = np.random.default_rng(seed)

    def describe(self) -> dict:
        return {"matcher": "oracle", "stride": self.stride, "noise_px": self.noise_px, "keep": self.keep}

    def match_pairs(self, pairs, keys=None) -> list[Matches]:
        s = self.scene
        H, W = s.images.shape[1:3]
        h, w = H // self.stride, W // self.stride
        i0 = [self.index[os.path.basename(p.image0)] for p in pairs]
        i1 = [self.index[os.path.basename(p.image1)] for p in pairs]
        x1, prob = get_gt_warp(
            s.depths[i0],
            s.depths[i1],
            s.cam2world[i0],
            s.cam2world[i1],
            *[np.repeat(s.K[None], len(pairs), 0)] * 2,
            h,
            w,
        )
        x1, prob = np.asarray(x1), np.asarray(prob) > 0
        ys, xs = np.mgrid[:h, :w]
        grid = np.stack([(xs + 0.5) * W / w, (ys + 0.5) * H / h], -1).astype(np.float32)
        out = []
        for b in range(len(pairs)):
            valid = prob[b]
            if self.keep < 1:
                valid = valid & (self.rng.random(valid.shape) < self.keep)
            k0 = grid[valid]
            k1 = ((x1[b][valid] + 1) / 2 * np.array([W, H])).astype(np.float32)
            if self.noise_px:
                k1 = k1 + self.rng.normal(0, self.noise_px, k1.shape).astype(np.float32)
            conf, src = np.ones(len(k0), np.float32), np.ones(len(k0), np.int8)
            out.append(Matches(k0, k1, k0, k1, conf, src, None, None))
        return out


# ------------------------------------------------------------------------------------------ corridor
# A long capture: a camera walking down a corridor, looking ahead-left at a textured wall with boxes on
# the floor, so that view i overlaps only the views a few steps before and after it (as a video of a walk
# does), unlike the arc of make_multiview_scene where every view sees every other one.
CORRIDOR_SEGMENT = 3.0  # corridor length of one block of textured quads (its own textures, its own seed)
_CORRIDOR_X, _CORRIDOR_TOP = 2.0, -1.5  # walls at x = +-2; ceiling at y = -1.5, floor at y = _FLOOR_Y


def corridor_segment(seed: int, s: int) -> list:
    """The quads of block ``s`` of the corridor (z in ``[s L, (s + 1) L]``): floor, ceiling, both walls
    and 0-2 boxes against the left wall; deterministic in ``(seed, s)``, so any block is made on demand."""
    from spider_jax.data.synthetic import _FLOOR_Y, _box, _rect

    rng = np.random.default_rng([seed, 7717, s])
    L, X, top = CORRIDOR_SEGMENT, _CORRIDOR_X, _CORRIDOR_TOP
    z = s * L
    quads = [
        _rect(rng, (-X, _FLOOR_Y, z), (0, 0, L), (2 * X, 0, 0)),  # floor
        _rect(rng, (-X, top, z), (0, 0, L), (2 * X, 0, 0)),  # ceiling
        _rect(rng, (-X, top, z), (0, 0, L), (0, _FLOOR_Y - top, 0)),  # left wall
        _rect(rng, (X, top, z), (0, 0, L), (0, _FLOOR_Y - top, 0)),  # right wall
    ]
    for _ in range(int(rng.integers(0, 3))):
        size = rng.uniform(0.4, 1.0, 3)
        quads += _box(rng, -X + 0.6 + rng.uniform(0, 0.6), z + rng.uniform(0.5, L - 0.5), size, rng.uniform(0, 1.5))
    return quads


def corridor_K(H: int, W: int) -> np.ndarray:
    """OpenCV ``K`` of the corridor views (focal 0.9 W, a 58 degree horizontal field of view)."""
    f = 0.9 * W
    return np.array([[f, 0.0, W / 2 - 0.5], [0.0, f, H / 2 - 0.5], [0.0, 0.0, 1.0]])


def corridor_poses(n_views: int, step: float = 0.5, seed: int = 0, yaw_deg: float = 55.0) -> np.ndarray:
    """``[n, 4, 4]`` camera-to-world poses: ``step`` apart along the corridor (+z), looking ``yaw_deg``
    to the left of it and slightly down, with a little jitter of position, direction and roll."""
    from spider_jax.data.synthetic import look_at

    rng = np.random.default_rng([seed, 9151])
    poses = []
    for i in range(n_views):
        eye = np.array([0.8 + rng.uniform(-0.2, 0.2), 0.2 + rng.uniform(-0.15, 0.15), 1.0 + i * step])
        a = np.deg2rad(yaw_deg + rng.uniform(-5, 5))
        ahead = np.array([-np.sin(a), 0.15 + rng.uniform(-0.05, 0.05), np.cos(a)])
        poses.append(look_at(eye, eye + ahead, np.deg2rad(rng.uniform(-3, 3))))
    return np.stack(poses)


def corridor_view(seed, T, K, H, W, supersample=1, segments: dict | None = None):
    """``(image, depth)`` of the corridor of ``seed`` from the camera-to-world pose ``T``: only the blocks
    a view can see (1 unit behind the camera to 7.5 ahead; it looks ahead-left, at most ~6.5 units far)
    are made and ray-cast. ``segments``: a cache of blocks, pruned to the ones this view sees."""
    from spider_jax.data.synthetic import render

    segments = {} if segments is None else segments
    z = T[2, 3]
    near = range(max(0, int((z - 1.0) // CORRIDOR_SEGMENT)), int((z + 7.5) // CORRIDOR_SEGMENT) + 1)
    for s in [s for s in segments if s not in near]:
        del segments[s]
    quads = [q for s in near for q in segments.setdefault(s, corridor_segment(seed, s))]
    return render(quads, K, T, H, W, supersample)


class LazyStack:
    """A ``[n, ...]`` stack of per-view files read on indexing (``load``: ``np.load`` by default; the
    oracle's depth maps): a long scene's views are never all in memory. ``stack[[i, j]]`` -> ``[2, ...]``."""

    def __init__(self, paths, shape, load=np.load):
        self.paths, self.shape, self.load = list(paths), (len(paths), *shape), load

    def __len__(self):
        return len(self.paths)

    def __getitem__(self, idx):
        if isinstance(idx, (int, np.integer)):
            return self.load(self.paths[idx])
        return np.stack([self.load(self.paths[i]) for i in idx])


def _load_png(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


def write_corridor_scene(root, n_views: int, H: int = 144, W: int = 192, seed: int = 0, step: float = 0.5,
                         supersample: int = 1) -> MultiViewScene:  # fmt: skip
    """Render ``n_views`` corridor views into ``root``: ``images/view_NNNN.png``, ``depth/view_NNNN.npy``,
    the true model in ``gt/`` (COLMAP text) and ``scene.json``; returns the scene with lazy images and
    depths (:class:`LazyStack`), so memory stays flat in ``n_views``. Views already on disk (same
    ``scene.json``) are kept: a longer scene of the same seed and step extends a shorter one's prefix."""
    import json

    from PIL import Image

    K = corridor_K(H, W)
    poses = corridor_poses(n_views, step, seed)
    names = [f"view_{k:04d}.png" for k in range(n_views)]
    img_dir, depth_dir = os.path.join(root, "images"), os.path.join(root, "depth")
    os.makedirs(img_dir, exist_ok=True)
    os.makedirs(depth_dir, exist_ok=True)
    meta = {"H": H, "W": W, "seed": seed, "step": step, "supersample": supersample}
    meta_path = os.path.join(root, "scene.json")
    fresh = True
    if os.path.exists(meta_path):
        with open(meta_path) as fh:
            fresh = json.load(fh) != meta
    with open(meta_path, "w") as fh:
        json.dump(meta, fh)
    segments: dict = {}
    for name, T in zip(names, poses):
        img_path, depth_path = os.path.join(img_dir, name), os.path.join(depth_dir, name[:-4] + ".npy")
        if not fresh and os.path.exists(img_path) and os.path.exists(depth_path):
            continue
        image, depth = corridor_view(seed, T, K, H, W, supersample, segments)
        Image.fromarray(image).save(img_path)
        np.save(depth_path, depth)
    write_colmap_text_model(os.path.join(root, "gt"), names, poses, K, H, W)
    return read_corridor_scene(root, n_views)


def read_corridor_scene(root, n_views: int | None = None) -> MultiViewScene:
    """The scene that :func:`write_corridor_scene` wrote (its first ``n_views`` views), images and depths lazy."""
    import json

    with open(os.path.join(root, "scene.json")) as fh:
        meta = json.load(fh)
    H, W = meta["H"], meta["W"]
    names = sorted(os.listdir(os.path.join(root, "images")))[:n_views]
    n = len(names)
    K = corridor_K(H, W)
    depths = LazyStack([os.path.join(root, "depth", nm[:-4] + ".npy") for nm in names], (H, W))
    images = LazyStack([os.path.join(root, "images", nm) for nm in names], (H, W, 3), _load_png)
    return MultiViewScene(images, depths, K, corridor_poses(n, meta["step"], meta["seed"]), names)
