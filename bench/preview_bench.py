"""How long calibrate's previews take (``preview.png`` and ``scene.glb``, :mod:`spider_jax.sfm.preview`) at many
views: a pycolmap Reconstruction built in memory (``--views`` cameras along a corridor, ``--points`` points
with colours; no images, no mapping), then each step timed as the pipeline runs it.

    PYTHONPATH=. python bench/preview_bench.py --views 1000 --points 300000

Prints one JSON line: seconds of reading the arrays from the model, drawing + PNG encoding, the glb, and
the sizes written. The first glb call also imports trimesh (timed apart, ``import_trimesh``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def build_reconstruction(n_views: int, n_points: int, seed: int = 0):
    """Cameras every 0.5 units along +x looking at +y (image up = +z), points on the corridor's walls."""
    import pycolmap

    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=192, height=144, params=[170.0, 170.0, 96.0, 72.0], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # cam_from_world rows: its x, y, z axes in the world
    for k in range(n_views):
        center = np.array([0.5 * k, 0.0, 0.0])
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ center)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{k:05d}.png", camera_id=1, image_id=k + 1), pose)
    xs = rng.uniform(-2, 0.5 * n_views + 2, n_points)
    side = rng.choice([-2.0, 3.0], n_points)  # two walls
    xyz = np.stack([xs, side + rng.normal(0, 0.05, n_points), rng.uniform(-1, 1.5, n_points)], 1)
    colors = rng.integers(0, 256, (n_points, 3)).astype(np.uint8)
    for p, c in zip(xyz, colors, strict=True):
        rec.add_point3D(p, pycolmap.Track(), c)
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=1000)
    ap.add_argument("--points", type=int, default=300_000)
    args = ap.parse_args(argv)
    from spider_jax.sfm import preview as pv

    rec = build_reconstruction(args.views, args.points)
    row = {"views": args.views, "points": args.points}
    t = time.perf_counter()
    scene = pv.reconstruction_arrays(rec)
    row["arrays_s"] = time.perf_counter() - t
    t = time.perf_counter()
    png = pv.png_bytes(pv.render_preview(scene, pv.caption_lines(args.views, args.views, args.points, 0.5)))
    row["png_s"] = time.perf_counter() - t
    t = time.perf_counter()
    import trimesh  # noqa: F401

    row["import_trimesh_s"] = time.perf_counter() - t
    t = time.perf_counter()
    glb = pv.scene_glb(scene)
    row["glb_s"] = time.perf_counter() - t
    row |= {"png_mb": len(png) / 1e6, "glb_mb": len(glb) / 1e6, "glb_points": len(scene.points)}
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
