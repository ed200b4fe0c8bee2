"""ZEB (GIM's zero-shot benchmark, ``eval.py --bench zeb``) on a miniature ``zeb/`` folder: synthetic
scenes written in GIM's layout for all twelve datasets (each with the scene ids, image names, separators
and extension rules of GIM's loaders), a known-answer check with exact matches, agreement with the
MegaDepth-1500 layout of the same pairs, and the results file."""

from __future__ import annotations

import csv
import importlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from spider_jax.api import Matches
from spider_jax.data import synthetic as S
from spider_jax.eval import megadepth, run_benchmark, zeb
from spider_jax.eval.common import run_pose
from spider_jax.matchers import SiftPairMatcher
from spider_jax.preprocess import load_image
from spider_jax.testing import layouts as L

from .test_eval import H, W

eval_cli = importlib.import_module("eval")
N_MD = 2  # synthetic pairs 0 and 1 (pair 2 is nearly planar: two essential matrices fit its exact matches)

# Scene ids and image names shaped like GIM's (dump/zeb identifiers): what the separators are chosen for.
NAMES = {
    "gl3d": ("000000000000000000000000", "{:08d}.jpg"),
    "blendedmvs": ("57f8d9bbe73f6760f10e916a", "{:08d}.jpg"),
    "eth3di": ("delivery_area", "DSC_{:04d}.JPG"),
    "eth3do": ("courtyard", "DSC_{:04d}.JPG"),
    "kitti": ("2011_09_30_drive_0018_sync", "{:06d}.png"),
    "robotcarweather": ("2014-06-26-09-31-18", "14037751964{:05d}"),
    "robotcarseason": ("2015-02-03-08-45-10", "14229531301{:05d}"),
    "robotcarnight": ("2014-11-14-16-34-33", "14159849562{:05d}"),
    "multifov": ("urban", "img{:04d}_0"),
    "scenenet": ("10", "{}"),
    "iclnuim": ("livingroom1", "{:05d}"),
    "gtasfm": ("20190127_154841", "image_{}"),
}


class ExactPoseMatcher:
    """Exact matches from the synthetic scene: image-0 pixel centres (OpenCV coordinates, stride 3) at their
    ray-cast depth, projected into image 1, kept where image 1 sees the same surface (depth within 1%)."""

    def __init__(self, pairs_by_name):
        self.pairs = pairs_by_name

    def match_pairs(self, pairs, keys):
        out = []
        for p in pairs:
            g = self.pairs[p.name]
            v, u = np.mgrid[1 : H - 1 : 3, 1 : W - 1 : 3].reshape(2, -1)
            z = g["depth0"][v, u].astype(np.float64)
            X = (np.linalg.inv(g["K0"]) @ np.stack([u, v, np.ones_like(u)]) * z).T
            X1 = (np.linalg.inv(g["cam2world1"]) @ g["cam2world0"] @ np.c_[X, np.ones(len(X))].T)[:3].T
            x1 = (g["K1"] @ X1.T).T
            k1 = x1[:, :2] / x1[:, 2:]
            r = np.round(k1).astype(int)
            ok = (z > 0) & (X1[:, 2] > 0) & (r[:, 0] >= 0) & (r[:, 0] < W) & (r[:, 1] >= 0) & (r[:, 1] < H)
            d1 = np.where(ok, g["depth1"][np.clip(r[:, 1], 0, H - 1), np.clip(r[:, 0], 0, W - 1)], 0)
            ok &= np.abs(d1 - X1[:, 2]) < 0.01 * X1[:, 2]
            k0 = np.c_[u, v][ok].astype(np.float64)
            out.append(Matches(k0, k1[ok], k0, k1[ok], np.ones(ok.sum()), np.ones(ok.sum(), np.int8), p.K0, p.K1))
        return out


def write_zeb_pair(root: Path, ds: zeb.ZebDataset, scene: str, names, images, K0, K1, T_0to1, tag: str) -> None:
    """One pair in GIM's layout: ``{scene}{sep}{tag}.txt`` (one line) and the two ``.png`` images."""
    folder = root / ds.folder
    folder.mkdir(parents=True, exist_ok=True)
    for name, image in zip(names, images):
        stem = name.rpartition(".")[0] if ds.strip_ext else name
        Image.fromarray(image).save(folder / f"{scene}{ds.sep}{stem}.png")
    values = [*names, "0.5", "0.5", *(repr(float(v)) for v in (*np.ravel(K0), *np.ravel(K1), *np.ravel(T_0to1)))]
    (folder / f"{scene}{ds.sep}{tag}.txt").write_text(" ".join(values) + "\n")


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """``md``: a MegaDepth-1500 layout of synthetic pairs 0..2; ``zeb``: the same pairs in GIM's layout,
    both in gl3d (in MegaDepth-1500's order) and one in each other dataset. Images are the
    MegaDepth JPEGs decoded once, so both layouts hold the same pixels."""
    base = tmp_path_factory.mktemp("zeb")
    L.write_megadepth1500_layout(str(base / "md"), N_MD, H=H, W=W, seed=0)
    md = megadepth.load_pairs(base / "md")
    images = [(load_image(p.image0), load_image(p.image1)) for p in md]
    T44 = [np.r_[p.T_0to1, [[0, 0, 0, 1]]] for p in md]
    index = {}  # ZEB pair name -> synthetic pair index
    for k, ds in enumerate(zeb.DATASETS):
        scene, fmt = NAMES[ds.folder]
        for j in range(N_MD) if ds.folder == "gl3d" else [k % N_MD]:
            names = [fmt.format(10 * j + 1), fmt.format(10 * j + 2)]
            write_zeb_pair(base / "zeb", ds, scene, names, images[j], md[j].K0, md[j].K1, T44[j], f"{j}")
            index[f"{ds.folder}/{scene}#{names[0]}#{names[1]}"] = j
    # a duplicate of gl3d's first pair under another file name: GIM drops repeated (scene, name0, name1)
    gl3d = base / "zeb" / "gl3d"
    (gl3d / f"{NAMES['gl3d'][0]}_dup.txt").write_text((gl3d / f"{NAMES['gl3d'][0]}_0.txt").read_text())
    return base, md, index


def test_layout_rules_of_all_twelve_datasets(layouts):
    base, _, index = layouts
    pairs = zeb.load_pairs(base / "zeb")
    assert sorted(p.name for p in pairs) == sorted(index)  # duplicate dropped, every dataset found
    assert [zeb.dataset_of(p.name) for p in pairs] == ["gl3d"] * N_MD + [d.folder for d in zeb.DATASETS[1:]]
    by = {zeb.dataset_of(p.name): p for p in pairs}
    assert os.path.basename(by["kitti"].image0) == "2011_09_30_drive_0018_sync-000001.png"
    assert os.path.basename(by["robotcarnight"].image0) == "2014-11-14-16-34-33_1415984956200011.png"
    assert os.path.basename(by["eth3di"].image0) == "delivery_area-DSC_0001.png"
    assert os.path.basename(by["gtasfm"].image1) == "20190127_154841-image_12.png"
    assert os.path.basename(by["blendedmvs"].image0) == "57f8d9bbe73f6760f10e916a_00000011.png"
    # zeb/ itself or its parent as the data root; subsets; per-dataset caps
    assert [p.name for p in zeb.load_pairs(base)] == [p.name for p in pairs]
    sub = zeb.load_pairs(base / "zeb", datasets=["kitti", "gl3d"], max_pairs_per_dataset=2)
    assert [zeb.dataset_of(p.name) for p in sub] == ["gl3d", "gl3d", "kitti"]


def test_known_answer_exact_matches(layouts):
    """Exact correspondences through the SPIDER protocol: mean AUC@5 >= 99 (at 128x96, f ~ 110 px, 0.5 px
    still admits a ~1.5 deg translation now and then: OpenCV's RANSAC keeps a minimal-sample model)."""
    base, _, index = layouts
    pairs = zeb.load_pairs(base / "zeb")
    gt = {n: S.make_pair(j, H, W) for n, j in index.items()}
    summary, rows = run_benchmark("zeb", pairs, ExactPoseMatcher(gt))
    assert set(summary["per_dataset"]) == {d.folder for d in zeb.DATASETS}
    assert all(v["auc5"] >= 95 for v in summary["per_dataset"].values()), summary["per_dataset"]
    assert summary["auc5"] >= 99 and summary["n_pairs"] == len(pairs) == N_MD + 11
    assert summary["n_failed_estimates"] == 0
    means = np.mean([v["auc10"] for v in summary["per_dataset"].values()])
    assert summary["auc10"] == pytest.approx(means) and summary["per_dataset"]["gl3d"]["n_pairs"] == N_MD
    assert rows[0]["dataset"] == "gl3d" and summary["estimator"]["name"] == "opencv"


def test_agrees_with_the_megadepth_layout(layouts):
    """The same pairs read from GIM's layout and from MegaDepth-1500's give the same K, T and, with SIFT,
    the same pose errors pair by pair."""
    base, md, _ = layouts
    gl3d = zeb.load_pairs(base / "zeb", datasets=["gl3d"])
    assert len(gl3d) == len(md) == N_MD
    for p, q in zip(gl3d, md):
        assert np.allclose(p.K0, q.K0, rtol=0, atol=1e-12) and np.allclose(p.K1, q.K1, rtol=0, atol=1e-12)
        assert np.allclose(p.T_0to1, q.T_0to1, rtol=0, atol=1e-12)
        assert np.array_equal(load_image(p.image0), load_image(q.image0))
    a, rows_a = run_pose(gl3d, SiftPairMatcher())
    b, rows_b = run_pose(md, SiftPairMatcher())
    assert [r["e_pose_mean"] for r in rows_a] == [r["e_pose_mean"] for r in rows_b]
    assert a["auc5"] == b["auc5"] and a["auc20"] > 30


def test_cli_results_file(layouts, tmp_path, capsys):
    base, _, _ = layouts
    out = tmp_path / "zeb.json"
    args = ["--bench", "zeb", "--data-root", str(base / "zeb"), "--matcher", "sift", "--datasets", "gl3d,kitti"]
    assert eval_cli.main([*args, "--max-pairs-per-dataset", "2", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["per_dataset"]) == {"gl3d", "kitti"} and res["n_pairs"] == 3
    assert set(res["per_dataset"]["gl3d"]) >= {"auc5", "auc10", "auc20", "n_pairs"}
    assert res["auc5"] == pytest.approx(np.mean([v["auc5"] for v in res["per_dataset"].values()]))
    assert res["config"]["bench"] == "zeb" and res["estimator"]["name"] == "opencv"
    with open(out.with_suffix(".csv")) as f:
        assert [r["dataset"] for r in csv.DictReader(f)] == ["gl3d", "gl3d", "kitti"]
    assert "kitti" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--datasets", "gl3d,mars"], "unknown ['mars']"),
        (["--bench", "megadepth1500", "--datasets", "gl3d"], "only apply to --bench zeb"),
    ],
)
def test_cli_refusals(layouts, capsys, extra, needle):
    base, _, _ = layouts
    args = ["--bench", "zeb", "--data-root", str(base / "zeb"), "--matcher", "sift", *extra]
    assert eval_cli.main(args) == 2
    assert needle in capsys.readouterr().err


def test_dataset_errors(tmp_path, capsys):
    (tmp_path / "kitti").mkdir()
    (tmp_path / "kitti" / "x-1.txt").write_text("a.png b.png 0.5 0.5 1 2 3\n")
    args = ["--bench", "zeb", "--data-root", str(tmp_path), "--matcher", "sift"]
    assert eval_cli.main(args) == 2
    err = capsys.readouterr().err
    assert "x-1.txt" in err and "38 tokens" in err and "Expected layout" in err
    assert eval_cli.main([*args[:3], str(tmp_path / "none"), *args[4:]]) == 2
    assert "no ZEB dataset folder" in capsys.readouterr().err
