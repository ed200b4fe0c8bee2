"""Known intrinsics held fixed, refined, or self-calibrated: registered images, AUC@30 and the written camera.

    PYTHONPATH=. python bench/intrinsics_bench.py --views 12 --size 480x640 --workdir /tmp/intrinsics_bench
    PYTHONPATH=. python bench/intrinsics_bench.py --scene corridor --views 60 --size 144x192 --pairs sequential:5

One synthetic scene with one PINHOLE camera: an arc of views around a textured room
(:func:`spider_jax.testing.scenes.make_multiview_scene`) or a walk down a corridor
(:func:`~spider_jax.testing.scenes.write_corridor_scene`); SIFT matches computed once and shared by the three
runs (the match cache), then ``calibrate`` with

* ``fixed``: ``--camera-params`` the true ``fx,fy,cx,cy`` (held fixed by bundle adjustment, the default),
* ``refined``: the same with ``--refine-intrinsics``,
* ``self``: no intrinsics (COLMAP's self-calibration from its EXIF-less prior),

each scored against the true model. Prints one JSON line per mode and a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", default="480x640", help="HxW")
    ap.add_argument("--scene", default="arc", choices=("arc", "corridor"))
    ap.add_argument("--pairs", default="exhaustive")
    ap.add_argument("--arc", type=float, default=70.0, help="degrees the views spread over (--scene arc)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/intrinsics_bench")
    args = ap.parse_args(argv)

    from spider_jax.sfm.matching import make_calibration_matcher
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.sfm.scores import read_model
    from spider_jax.testing import scenes

    H, W = (int(v) for v in args.size.split("x"))
    root = os.path.join(args.workdir, f"{args.scene}_{args.views}_{H}x{W}_{args.arc:g}_{args.seed}")
    if args.scene == "corridor":
        scene = scenes.write_corridor_scene(root, args.views, H=H, W=W, seed=args.seed)
    else:
        scene = scenes.make_multiview_scene(args.views, H=H, W=W, seed=args.seed, arc_deg=args.arc)
        if not os.path.exists(os.path.join(root, "gt", "images.txt")):
            scenes.write_scene(scene, os.path.join(root, "images"), os.path.join(root, "gt"))
    true = np.array(scenes.colmap_params(scene.K), np.float64)
    matcher, extra = make_calibration_matcher("sift")
    rows = []
    for mode in ("fixed", "refined", "self"):
        known = {} if mode == "self" else {"camera_params": ",".join(f"{v!r}" for v in true.tolist())}
        s = calibrate(
            os.path.join(root, "images"), os.path.join(args.workdir, "out"), matcher, camera_model="PINHOLE",
            pairs=args.pairs, single_camera=True, gt_dir=os.path.join(root, "gt"), progress=False, config=extra,
            overwrite=True, refine_intrinsics=mode == "refined", **known,
        )  # fmt: skip
        (cam,) = read_model(os.path.join(args.workdir, "out", "sparse", "0")).cameras.values()
        got = np.asarray(cam.params, np.float64)
        row = {"scene": args.scene, "pairs": args.pairs, "mode": mode, "summary_intrinsics": s["config"]["intrinsics"],
               "registered": s["registered"],
               "views": args.views, "auc30": round(s["scores"]["auc30"], 1), "rra5": round(s["scores"]["rra5"], 1),
               "true_params": true.round(2).tolist(), "written_params": got.round(2).tolist(),
               "max_rel_param_change": float(np.max(np.abs(got - true) / true))}  # fmt: skip
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\n| intrinsics | registered | AUC@30 | RRA@5 | written fx, fy, cx, cy |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['registered']}/{r['views']} | {r['auc30']} | {r['rra5']} | "
              f"{', '.join(f'{v:g}' for v in r['written_params'])} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
