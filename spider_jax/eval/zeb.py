"""ZEB, GIM's zero-shot evaluation benchmark (``test.py``, ``tools/metrics.py`` of ``xuelunshen/gim``): twelve
datasets, AUC per dataset and their mean.

The layout is GIM's ``zeb/`` download (``xuelunshen/gim``, ``datasets/*/*.py``): one folder per dataset,
named after GIM's benchmark key in lower case; in it one ``.txt`` per pair whose single line is

    name0 name1 covis0 covis1 K0(9) K1(9) T_0to1(16)      (row-major; K of the stored images,
                                                           T_0to1 = camera 0 -> camera 1, 4x4)

and the images beside it. GIM's loaders differ per dataset in two details, reproduced here (table
:data:`DATASETS`): the separator between scene and image name, both in the ``.txt`` stem (the scene id is
the stem up to the first separator) and in the image name ``{scene}{sep}{name}.png``; and whether the
extension of ``name`` is dropped first. Scene ids with ``_`` (KITTI ``2011_09_30_drive_0018_sync``) use
``-``; scene ids with ``-`` (RobotCar ``2014-11-14-16-34-33``) use ``_``. When GIM's image name is missing,
the other separator and extension rule are tried before reporting the file.

Pairs are sorted as GIM sorts its lines (scene, then the tokens) and duplicate ``(scene, name0, name1)``
ids are dropped (GIM's ``identifiers``). Every pair is scored with the SPIDER protocol (``benchmark_two``:
five shuffled estimates, failures 90°, trapezoid AUC), not GIM's single-RANSAC recall; results are
AUC@5/10/20 per dataset and their unweighted mean (GIM's "Mean AUC@5°"), over the datasets present.
"""

from __future__ import annotations

import glob
import os
from typing import NamedTuple

import numpy as np

from spider_jax.eval.common import POSE_THRESHOLDS, PosePair, _pose_summary, check_image_files, dataset_error, pose_rows


class ZebDataset(NamedTuple):
    folder: str  # GIM's benchmark key, lower case (datasets/data.py: seq_names = [benchmark.lower()])
    column: str  # the column of GIM's / SPIDER's table
    title: str
    sep: str  # separator between scene id and image name
    strip_ext: bool  # GIM drops the extension of the listed name (name.rpartition('.')[0])


DATASETS = (
    ZebDataset("gl3d", "GL3", "GL3D", "_", True),
    ZebDataset("blendedmvs", "BLE", "BlendedMVS", "_", True),  # GIM reads it with GL3DDataset
    ZebDataset("eth3di", "ETI", "ETH3D indoor", "-", True),
    ZebDataset("eth3do", "ETO", "ETH3D outdoor", "-", True),
    ZebDataset("kitti", "KIT", "KITTI", "-", True),
    ZebDataset("robotcarweather", "WEA", "RobotCar Weather", "_", False),
    ZebDataset("robotcarseason", "SEA", "RobotCar Season", "_", False),
    ZebDataset("robotcarnight", "NIG", "RobotCar Night", "_", False),
    ZebDataset("multifov", "MUL", "Multi-FoV", "-", False),
    ZebDataset("scenenet", "SCE", "SceneNet RGB-D", "-", False),
    ZebDataset("iclnuim", "ICL", "ICL-NUIM", "-", False),
    ZebDataset("gtasfm", "GTA", "GTA-SfM", "-", False),
)
BY_FOLDER = {d.folder: d for d in DATASETS}
N_TOKENS = 2 + 2 + 9 + 9 + 16

LAYOUT = f"""\
  {{root}}/{{dataset}}/ for any of: {", ".join(BY_FOLDER)}   (GIM's zeb/ folder; {{root}}/zeb/ also accepted)
  {{root}}/{{dataset}}/{{scene}}{{sep}}....txt  one pair per file, one line of {N_TOKENS} tokens:
      name0 name1 covis0 covis1 K0 (9, row-major) K1 (9) T_0to1 (16, row-major 4x4, camera 0 -> camera 1)
  {{root}}/{{dataset}}/{{scene}}{{sep}}{{name}}.png  the images; sep is '_' for gl3d, blendedmvs and robotcar*,
      '-' for the others; name drops its extension for gl3d, blendedmvs, eth3di, eth3do, kitti"""


def _root(root) -> str:
    """``root``, or ``root/zeb`` when only that holds dataset folders."""
    nested = os.path.join(root, "zeb")
    has = lambda r: any(os.path.isdir(os.path.join(r, f)) for f in BY_FOLDER)  # noqa: E731
    return nested if not has(root) and has(nested) else str(root)


def _image(folder: str, ds: ZebDataset, scene: str, name: str) -> str:
    """GIM's image path for ``name``, or the first existing variant (other separator / extension rule)."""
    stem = name.rpartition(".")[0] if "." in name else name
    first = (stem if ds.strip_ext else name), (name if ds.strip_ext else stem)
    other = "-" if ds.sep == "_" else "_"
    candidates = [os.path.join(folder, f"{scene}{s}{n}.png") for s in (ds.sep, other) for n in first]
    return next((c for c in candidates if os.path.isfile(c)), candidates[0])


def _parse(path: str, ds: ZebDataset) -> tuple[str, list[str]]:
    stem = os.path.splitext(os.path.basename(path))[0]
    with open(path) as f:
        tokens = f.readline().split()
    if len(tokens) != N_TOKENS:
        raise dataset_error(path, f"expected one line of {N_TOKENS} tokens, got {len(tokens)}", LAYOUT)
    return stem.split(ds.sep)[0], tokens


def dataset_pairs(root, ds: ZebDataset, max_pairs: int | None = None) -> list[PosePair]:
    """The pairs of one dataset folder, in GIM's order, duplicates dropped, the first ``max_pairs``."""
    folder = os.path.join(_root(root), ds.folder)
    lines = sorted([scene, *tokens] for scene, tokens in (_parse(p, ds) for p in glob.glob(f"{folder}/*.txt")))
    pairs, seen = [], set()
    for scene, name0, name1, *rest in lines:
        if max_pairs is not None and len(pairs) >= max_pairs:
            break
        if (scene, name0, name1) in seen:
            continue
        seen.add((scene, name0, name1))
        try:
            values = np.array(rest[2:], np.float64)
        except ValueError as e:
            where = os.path.join(folder, f"{scene}{ds.sep}*.txt")
            raise dataset_error(where, f"pair {name0} {name1}: non-numeric entry ({e})", LAYOUT) from e
        K0, K1, T = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:].reshape(4, 4)
        if not np.isfinite(values).all():
            raise dataset_error(folder, f"pair {scene} {name0} {name1}: non-finite K or T_0to1", LAYOUT)
        image0, image1 = (_image(folder, ds, scene, n) for n in (name0, name1))
        pairs.append(PosePair(f"{ds.folder}/{scene}#{name0}#{name1}", image0, image1, K0, K1, T[:3]))
    return pairs


def present(root) -> list[ZebDataset]:
    r = _root(root)
    return [d for d in DATASETS if os.path.isdir(os.path.join(r, d.folder))]


def load_pairs(root, max_pairs=None, datasets=None, max_pairs_per_dataset=None) -> list[PosePair]:
    """The pairs of every dataset folder present (or of ``datasets``, names of :data:`DATASETS`), dataset
    by dataset in :data:`DATASETS` order; ``max_pairs_per_dataset`` first of each, then ``max_pairs`` overall."""
    if datasets:
        unknown = [d for d in datasets if d not in BY_FOLDER]
        if unknown:
            raise ValueError(f"--datasets: unknown {unknown}; ZEB's are {', '.join(BY_FOLDER)}")
        wanted = [BY_FOLDER[d] for d in BY_FOLDER if d in datasets]
        absent = [d.folder for d in wanted if d not in present(root)]
        if absent:
            raise dataset_error(os.path.join(_root(root), absent[0]), f"dataset folder(s) {absent} not found", LAYOUT)
    else:
        wanted = present(root)
        if not wanted:
            raise dataset_error(root, "no ZEB dataset folder", LAYOUT)
    pairs = [p for d in wanted for p in dataset_pairs(root, d, max_pairs_per_dataset)][:max_pairs]
    if not pairs:
        raise dataset_error(root, "the dataset folders hold no pair .txt", LAYOUT)
    check_image_files(pairs, LAYOUT)
    return pairs


def dataset_of(pair_name: str) -> str:
    return pair_name.split("/", 1)[0]


def run_zeb(pairs, matcher, seed: int = 42, batch: int = 1, estimator="opencv", label="zeb"):
    """The SPIDER pose protocol on every pair; ``(summary, rows)``.

    ``summary['per_dataset']`` maps a dataset folder to ``{auc5, auc10, auc20, n_pairs}``; the top-level
    ``auc*`` are their unweighted means over the datasets present, ``n_pairs`` counts all pairs.
    """
    rows, errors, est = pose_rows(pairs, matcher, seed, batch, estimator, label)
    per_dataset = {}
    for d in DATASETS:
        idx = [i for i, p in enumerate(pairs) if dataset_of(p.name) == d.folder]
        if not idx:
            continue
        s = _pose_summary(np.concatenate([errors[i] for i in idx]), [rows[i] for i in idx])
        per_dataset[d.folder] = {f"auc{t}": s[f"auc{t}"] for t in POSE_THRESHOLDS} | {"n_pairs": len(idx)}
        per_dataset[d.folder] |= {"n_failed_estimates": s["n_failed_estimates"]}
    pooled = _pose_summary(np.concatenate(errors) if errors else np.zeros(0), rows)
    summary = {f"auc{t}": float(np.mean([v[f"auc{t}"] for v in per_dataset.values()])) for t in POSE_THRESHOLDS}
    summary |= {k: pooled[k] for k in ("n_pairs", "n_error_samples", "n_failed_estimates", "n_opencv_errors")}
    summary |= {"timing_s_per_pair": pooled["timing_s_per_pair"], "per_dataset": per_dataset}
    summary |= {"mean_over": "datasets present (unweighted)", "estimator": est.describe()}
    for row in rows:
        row["dataset"] = dataset_of(row["pair"])
    return summary, rows
