"""Deterministic synthetic two-view scenes with exact ground truth (a vectorised numpy ray-caster).

A scene is a room of textured rectangles (floor, back and side walls, boxes on the floor, a floating
poster) with flat, view-independent albedo, so a surface point has the same colour in both views. No ceiling:
rays above the walls hit nothing and get depth 0, which exercises the "invalid depth" paths.

Conventions:
  * World and camera frames follow OpenCV: x right, y **down**, z forward. Poses are 4x4 camera-to-world.
  * ``K`` is 3x3 in the **OpenCV** convention: the centre of pixel ``(i, j)`` is at coordinate ``(i, j)``.
    :func:`spider_jax.geometry.gt.get_gt_warp` shifts it by +0.5 to its centres-at-i+0.5 convention, so
    both place the same ray through each pixel centre.
  * ``depth`` is the z-depth in scene units at each pixel centre (float32, 0 where the ray misses).

Mini benchmarks of these scenes in the official file layouts are written by :mod:`spider_jax.testing.layouts`.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

_DOWN = np.array([0.0, 1.0, 0.0])  # world "down" (OpenCV y axis)
_FLOOR_Y = 1.5


class Quad(NamedTuple):
    """A textured rectangle ``origin + a u + b v`` with ``a, b in [0, 1]`` (``u`` orthogonal to ``v``).

    ``texture`` is ``[Ht, Wt, 3]`` float32 RGB in [0, 255]; its columns run along ``u``, its rows along ``v``.
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture: np.ndarray


# ----------------------------------------------------------------------------------------------------------
# Textures and scene
# ----------------------------------------------------------------------------------------------------------


def _texture(rng, size_u, size_v, texels_per_unit=64.0):
    """Multi-scale colour noise plus checkers or anti-aliased blobs; ``[Ht, Wt, 3]`` float32 in [0, 255]."""
    wt = int(np.clip(size_u * texels_per_unit, 32, 1024))
    ht = int(np.clip(size_v * texels_per_unit, 32, 1024))
    tex = np.zeros((ht, wt, 3), np.float32)
    # Octaves from coarse to one texel: structure at every scale, so matching works at every pyramid level.
    for k, cells in enumerate((2, 4, 8, 16, 32, 64, 128)):
        noise = rng.random((max(2, ht * cells // max(ht, wt)), max(2, wt * cells // max(ht, wt)), 3))
        tex += cv2.resize(noise.astype(np.float32), (wt, ht), interpolation=cv2.INTER_CUBIC) / (1.0 + 0.5 * k)
    tex = (tex - tex.min()) / (np.ptp(tex) + 1e-6) * 255.0
    if rng.random() < 0.5:
        period = rng.integers(4, 16)
        yy, xx = np.mgrid[:ht, :wt]
        checker = ((xx // period + yy // period) % 2).astype(np.float32)[..., None]
        tex = 0.6 * tex + 0.4 * checker * rng.uniform(0, 255, 3).astype(np.float32)
    else:
        canvas = tex.copy()
        for _ in range(int(wt * ht / 400)):
            centre = (int(rng.integers(wt)), int(rng.integers(ht)))
            colour = tuple(float(c) for c in rng.uniform(0, 255, 3))
            cv2.circle(canvas, centre, int(rng.integers(2, 12)), colour, -1, cv2.LINE_AA)
        tex = canvas
    return np.clip(tex * rng.uniform(0.6, 1.0), 0, 255).astype(np.float32)


def _rect(rng, origin, u, v):
    """A :class:`Quad` with a fresh texture sized to its edges."""
    origin, u, v = (np.asarray(a, np.float64) for a in (origin, u, v))
    return Quad(origin, u, v, _texture(rng, np.linalg.norm(u), np.linalg.norm(v)))


def _box(rng, centre_x, centre_z, size, yaw):
    """Six quads of a box standing on the floor; ``size = (sx, sy, sz)``, ``yaw`` about the world y axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    ex = np.array([c, 0.0, -s]) * size[0]
    ey = -_DOWN * size[1]
    ez = np.array([s, 0.0, c]) * size[2]
    o = np.array([centre_x, _FLOOR_Y, centre_z]) - ex / 2 - ez / 2
    # No bottom face: it lies on the floor and is never visible.
    faces = [(o, ex, ey), (o + ez, ex, ey), (o, ez, ey), (o + ex, ez, ey), (o + ey, ex, ez)]
    return [_rect(rng, *f) for f in faces]


def make_scene(rng):
    """Random room: floor, three walls, 3-5 boxes and a leaning poster. Returns a list of :class:`Quad`."""
    top = -4.0
    quads = [
        _rect(rng, (-5, _FLOOR_Y, 0), (10, 0, 0), (0, 0, 12)),  # floor
        _rect(rng, (-5, top, 11), (10, 0, 0), (0, _FLOOR_Y - top, 0)),  # back wall
        _rect(rng, (-5, top + rng.uniform(0, 2), 0), (0, 0, 11), (0, _FLOOR_Y - top, 0)),  # left wall
        _rect(rng, (5, top + rng.uniform(0, 2), 0), (0, 0, 11), (0, _FLOOR_Y - top, 0)),  # right wall
    ]
    for _ in range(rng.integers(3, 6)):
        size = rng.uniform(0.6, 1.8, 3)
        quads += _box(rng, rng.uniform(-3, 3), rng.uniform(4, 9), size, rng.uniform(0, np.pi / 2))
    # Poster: yawed by `turn`, leaning back by `lean`; v is built orthogonal to u, as Quad requires.
    turn, lean = rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)
    u = np.array([np.cos(turn), 0.0, np.sin(turn)]) * rng.uniform(1.0, 2.0)
    v_dir = np.array([-np.sin(lean) * np.sin(turn), np.cos(lean), np.sin(lean) * np.cos(turn)])
    v = v_dir * rng.uniform(0.8, 1.5)
    quads.append(_rect(rng, (rng.uniform(-2.5, 0.5), rng.uniform(-1.5, 0.0), rng.uniform(3, 6)), u, v))
    return quads


# ----------------------------------------------------------------------------------------------------------
# Cameras and ray casting
# ----------------------------------------------------------------------------------------------------------


def look_at(eye, target, roll=0.0):
    """Camera-to-world 4x4 of an OpenCV camera at ``eye`` looking at ``target``, rolled by ``roll`` rad."""
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(_DOWN, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    T = np.eye(4)
    T[:3, :3] = np.stack([c * x + s * y, -s * x + c * y, z], axis=1)
    T[:3, 3] = eye
    return T


def _bilinear(tex, a, b):
    """Bilinear, edge-clamped lookup of ``tex [Ht, Wt, 3]`` at surface coordinates ``a, b in [0, 1]``."""
    ht, wt = tex.shape[:2]
    x = np.clip(a * wt - 0.5, 0, wt - 1)
    y = np.clip(b * ht - 0.5, 0, ht - 1)
    x0 = np.minimum(x.astype(np.int64), wt - 2)
    y0 = np.minimum(y.astype(np.int64), ht - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = tex[y0, x0] * (1 - fx) + tex[y0, x0 + 1] * fx
    bottom = tex[y0 + 1, x0] * (1 - fx) + tex[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _cast(quads, eye, dirs, chunk=4096):
    """Nearest hit of rays ``eye + t dirs`` (``dirs [N, 3]``): ``(t [N] (inf = miss), quad id [N], a, b)``.

    All quads are intersected at once per chunk of rays: ``t = (o - e).n / d.n`` and the surface
    coordinates ``a = ((e - o).u + t d.u) / |u|^2`` (same for ``b``) need only three dot products per ray.
    """
    normal = np.stack([np.cross(q.u, q.v) for q in quads])  # [Q, 3]
    us, vs = np.stack([q.u for q in quads]), np.stack([q.v for q in quads])
    rel0 = eye - np.stack([q.origin for q in quads])  # [Q, 3]
    num = -np.sum(rel0 * normal, -1)
    eu, ev = np.sum(rel0 * us, -1), np.sum(rel0 * vs, -1)
    uu, vv = np.sum(us * us, -1), np.sum(vs * vs, -1)
    outs = []
    for start in range(0, len(dirs), chunk):
        d = dirs[start : start + chunk]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / (d @ normal.T)
        a = (eu + t * (d @ us.T)) / uu
        b = (ev + t * (d @ vs.T)) / vv
        hit = (t > 1e-6) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        t = np.where(hit, t, np.inf)
        ids = np.argmin(t, axis=1)
        rows = np.arange(len(d))
        best_t = t[rows, ids]
        outs.append((best_t, np.where(np.isfinite(best_t), ids, -1), a[rows, ids], b[rows, ids]))
    return tuple(np.concatenate(parts) for parts in zip(*outs))


def render(quads, K, T_c2w, H, W, supersample=3, background=(40.0, 40.0, 40.0)):
    """Ray-cast a view.

    Args:
      quads: the scene; K: 3x3 OpenCV intrinsics; T_c2w: 4x4 camera-to-world; H, W: image size in pixels.
      supersample: odd number of sub-pixel rays per axis (antialiasing); the centre ray gives the depth.

    Returns:
      ``image [H, W, 3]`` uint8 RGB and ``depth [H, W]`` float32 z-depth at pixel centres (0 = miss).
    """
    assert supersample % 2 == 1, "the centre sub-ray must hit the pixel centre"
    ss = supersample
    # Sub-pixel m of pixel i sits at i + (m + 0.5) / ss - 0.5 (OpenCV coordinates).
    us = (np.arange(W * ss) + 0.5) / ss - 0.5
    vs = (np.arange(H * ss) + 0.5) / ss - 0.5
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    # World rays R K^-1 [u, v, 1]: camera-frame z = 1, so the hit parameter t is the z-depth.
    M = T_c2w[:3, :3] @ np.linalg.inv(K)
    dirs = (uu[..., None] * M[:, 0] + vv[..., None] * M[:, 1] + M[:, 2]).reshape(-1, 3)
    t, ids, a, b = _cast(quads, T_c2w[:3, 3], dirs)
    colour = np.broadcast_to(np.asarray(background, np.float32), (len(t), 3)).copy()
    for q, quad in enumerate(quads):
        sel = ids == q
        colour[sel] = _bilinear(quad.texture, a[sel], b[sel])
    image = colour.reshape(H, ss, W, ss, 3).mean(axis=(1, 3))
    depth = np.where(np.isfinite(t), t, 0.0).reshape(H * ss, W * ss)[ss // 2 :: ss, ss // 2 :: ss]
    return np.clip(np.round(image), 0, 255).astype(np.uint8), depth.astype(np.float32)


def _intrinsics(rng, H, W):
    """OpenCV K: random focal (horizontal field of view ~53-71 deg), principal point near the centre."""
    f = W * rng.uniform(0.75, 1.0)
    cx = W / 2 - 0.5 + rng.uniform(-0.02, 0.02) * W
    cy = H / 2 - 0.5 + rng.uniform(-0.02, 0.02) * H
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def _camera_pair(rng):
    """Two camera-to-world poses: a lateral baseline of 0.4-1.0 units (scene depth 3-11) and a small roll."""
    eye0 = np.array([rng.uniform(-1, 1), rng.uniform(-0.6, 0.2), rng.uniform(0, 1)])
    target0 = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.8), 8.0])
    side = rng.choice([-1.0, 1.0])
    eye1 = eye0 + np.array([side * rng.uniform(0.4, 1.0), rng.uniform(-0.3, 0.3), rng.uniform(-0.8, 0.8)])
    target1 = target0 + rng.uniform(-0.8, 0.8, 3)
    roll0, roll1 = np.deg2rad(rng.uniform(-8, 8, 2))
    return look_at(eye0, target0, roll0), look_at(eye1, target1, roll1)


def make_pair(index, H=384, W=512, seed=0, same_intrinsics=False, supersample=3):
    """The synthetic pair number ``index``, identical for identical arguments.

    Returns:
      dict with ``image0, image1 [H, W, 3]`` uint8 RGB, ``depth0, depth1 [H, W]`` float32 z-depth (0 =
      invalid), ``K0, K1 [3, 3]`` float64 OpenCV intrinsics (equal if ``same_intrinsics``) and
      ``cam2world0, cam2world1 [4, 4]`` float64.
    """
    rng = np.random.default_rng([seed, index])
    quads = make_scene(rng)
    T0, T1 = _camera_pair(rng)
    K0 = _intrinsics(rng, H, W)
    K1 = K0.copy() if same_intrinsics else _intrinsics(rng, H, W)
    image0, depth0 = render(quads, K0, T0, H, W, supersample)
    image1, depth1 = render(quads, K1, T1, H, W, supersample)
    geometry = dict(depth0=depth0, depth1=depth1, K0=K0, K1=K1, cam2world0=T0, cam2world1=T1)
    return dict(image0=image0, image1=image1, **geometry)
