"""eval.py and spider_jax.eval end to end on synthetic mini benchmarks in the official file layouts
(MegaDepth-1500 as a zip and as LoFTR's numpy-1.x pickled scene info, ScanNet-1500, HPatches-style),
known-answer checks of the protocols, dataset errors, and
real pairs from the Debian/PyPI packages of ../shared/docs/REAL_DATA.md (skipped when not installed).

Real data: set ``SPIDER_TEST_DATA`` to a folder holding ``opencv-doc/`` (``dpkg -x`` of Debian's
``opencv-doc``) and/or ``scikit-image/`` (an unpacked scikit-image wheel), or install the packages."""

from __future__ import annotations

import csv
import importlib
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from spider_jax.api import Matches
from spider_jax.data import synthetic as S
from spider_jax.eval import aerial, megadepth, run_benchmark, scannet
from spider_jax.eval import homography as HB
from spider_jax.eval.common import HomographyPair, PosePair, run_pose
from spider_jax.geometry.coords import normalized_grid, to_pixel_coordinates
from spider_jax.geometry.gt import get_gt_warp
from spider_jax.geometry.homography import warp_points
from spider_jax.matchers import SiftPairMatcher
from spider_jax.testing import layouts as L

from .conftest import DATA
from .test_eval_files import to_loftr_layout

H, W, N = 96, 128, 3
eval_cli = importlib.import_module("eval")


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("bench")
    L.write_megadepth1500_layout(str(base / "md"), N, H=H, W=W, seed=0)
    L.write_scannet1500_layout(str(base / "sn"), N, H=H, W=W, seed=0)
    shutil.copytree(base / "md", base / "md_loftr")
    to_loftr_layout(base / "md_loftr")  # the form LoFTR distributes: pickled dicts, numpy.core names
    return base


def _run_cli(args, out: Path):
    rc = eval_cli.main([*args, "--out", str(out)])
    return rc, (json.loads(out.read_text()) if rc == 0 else None)


def _csv(path: Path):
    with open(path.with_suffix(".csv")) as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------------------------- end to end
@pytest.mark.parametrize("bench, root", [("megadepth1500", "md"), ("megadepth1500", "md_loftr"), ("scannet1500", "sn")])
def test_sift_end_to_end(roots, tmp_path, bench, root):
    rc, res = _run_cli(["--bench", bench, "--data-root", str(roots / root), "--matcher", "sift"], tmp_path / "r.json")
    assert rc == 0
    assert res["n_pairs"] == N and res["n_error_samples"] == 5 * N
    assert res["auc20"] > 30  # SIFT on textured synthetic scenes (measured ~88 on MegaDepth-style pairs)
    assert res["opencv_version"] == cv2.__version__ and res["config"]["matcher"] == "sift"
    assert res["estimator"]["name"] == "opencv" and res["estimator"]["threshold_px"] == 0.5
    assert res["estimator"]["confidence"] == 0.99999
    rows = _csv(tmp_path / "r.json")
    assert len(rows) == N and int(rows[0]["n_matches"]) > 10


@pytest.mark.slow  # compiles the micro model's batch-2 pass (shared with test_api when run together)
def test_spider_random_weights_end_to_end(roots, tmp_path):
    """The model path (micro architecture, random weights, 64-px coarse size, batched): runs, not accurate."""
    args = ["--bench", "scannet1500", "--data-root", str(roots / "sn"), "--random-weights", "--batch", "2"]
    args += ["--config", str(DATA / "micro.json"), "--coarse-size", "64", "--max-pairs", "2"]
    rc, res = _run_cli(args, tmp_path / "s.json")
    assert rc == 0 and res["n_pairs"] == 2
    assert res["config"]["model_config"]["enc_dim"] == 64 and res["config"]["bn_mode"] == "official"
    assert all(int(r["n_matches"]) >= 5000 for r in _csv(tmp_path / "s.json"))
    assert 0 <= res["auc20"] <= 100 and "match_median" in res["timing_s_per_pair"]


# ---------------------------------------------------------------------------------------------- known answers
class GroundTruthPoseMatcher:
    """Exact matches from the synthetic depth and poses: a stride-4 grid of image 0 warped into image 1.

    ``get_gt_warp`` works with pixel centres at ``i + 0.5``; the synthetic K are OpenCV (centres at ``i``),
    so the keypoints are shifted by -0.5 to be exact under those K."""

    def __init__(self, pairs_by_name):
        self.pairs = pairs_by_name

    def match_pairs(self, pairs, keys):
        out = []
        for p in pairs:
            g = self.pairs[p.name]
            args = [g[k][None] for k in ("depth0", "depth1", "cam2world0", "cam2world1", "K0", "K1")]
            x1, valid = get_gt_warp(*args, H // 4, W // 4)
            keep = np.asarray(valid[0]).ravel() > 0
            k0 = to_pixel_coordinates(np.asarray(normalized_grid(H // 4, W // 4)).reshape(-1, 2), H, W)[keep] - 0.5
            k1 = to_pixel_coordinates(np.asarray(x1[0]).reshape(-1, 2), H, W)[keep] - 0.5
            out.append(Matches(k0, k1, k0, k1, np.ones(len(k0)), np.ones(len(k0), np.int8), p.K0, p.K1))
        return out


def test_pose_protocol_known_answer(roots):
    """Ground-truth correspondences through the official pose protocol give AUC@20 ~ 100 on both layouts."""
    md = megadepth.load_pairs(roots / "md")
    sn = scannet.load_pairs(roots / "sn")
    scenes = megadepth.SCENES  # pair j of scene s is synthetic pair s + 5 j (round robin)
    gt = {p.name: S.make_pair(scenes.index(p.name.split("/")[0]) + 5 * int(p.name.split("/")[1]), H, W) for p in md}
    gt |= {p.name: S.make_pair(i, H, W, same_intrinsics=True) for i, p in enumerate(sn)}
    for pairs in (md, sn):
        summary, rows = run_pose(pairs, GroundTruthPoseMatcher(gt))
        assert summary["auc20"] >= 99 and summary["auc5"] >= 95, summary
        assert summary["n_failed_estimates"] == 0


def _write_aerial(root: Path, pairs: list[dict]) -> None:
    """An Aerial-MegaDepth layout: one scene folder ``0015_0`` with ``{image}.jpg`` and ``{image}.npz``."""
    (root / "0015_0").mkdir(parents=True)
    images = []
    for i, pair in enumerate(pairs):
        for view in ("0", "1"):
            name = f"im{i}_{view}"
            cv2.imwrite(str(root / "0015_0" / f"{name}.jpg"), pair["image" + view][..., ::-1])
            np.savez(root / "0015_0" / f"{name}.npz", intrinsics=pair["K" + view], cam2world=pair["cam2world" + view])
            images.append(name)
    rows = np.array([(0, 2 * i, 2 * i + 1, 0.5) for i in range(len(pairs))], dtype=object)
    np.savez(root / aerial.INDEX, scenes=np.array(["0015_0"]), images=np.array(images), pairs=rows)


def test_aerial_layout_known_answer(tmp_path):
    gt = [S.make_pair(i, H, W, seed=7) for i in range(2)]
    _write_aerial(tmp_path / "ae", gt)
    pairs = aerial.load_pairs(tmp_path / "ae")
    assert [p.name for p in pairs] == ["0015_0/im0_0-im0_1", "0015_0/im1_0-im1_1"]
    summary, _ = run_pose(pairs, GroundTruthPoseMatcher({p.name: g for p, g in zip(pairs, gt)}))
    assert summary["auc20"] >= 99, summary


def _hpatches(root: Path, seq: str, image, homographies) -> None:
    """An HPatches-style sequence: ``1.ppm`` = ``image``, ``k.ppm`` = image warped by ``H_1_k``."""
    d = root / seq
    d.mkdir(parents=True)
    h, w = image.shape[:2]
    cv2.imwrite(str(d / "1.ppm"), image[..., ::-1])
    for k, Hk in enumerate(homographies, start=2):
        cv2.imwrite(str(d / f"{k}.ppm"), cv2.warpPerspective(image, Hk, (w, h))[..., ::-1])
        np.savetxt(d / f"H_1_{k}", Hk)


def _random_homography(rng, h, w, shift=0.1):
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = (src + rng.uniform(-shift, shift, (4, 2)) * [w, h]).astype(np.float32)
    return cv2.getPerspectiveTransform(src, dst)


class GroundTruthHomographyMatcher:
    """Exact matches ``(p, H p)`` (+0.5 pixel centres, as the matchers return them) inside image 1."""

    def match_pairs(self, pairs, keys):
        out = []
        for p in pairs:
            h, w = cv2.imread(p.image0).shape[:2]
            k0 = np.stack(np.meshgrid(np.arange(4, w, 8), np.arange(4, h, 8)), -1).reshape(-1, 2) + 0.5
            k1 = warp_points(k0 - 0.5, p.H_0to1) + 0.5
            ok = (k1 > 0).all(1) & (k1[:, 0] < w) & (k1[:, 1] < h)
            out.append(
                Matches(k0[ok], k1[ok], k0[ok], k1[ok], np.ones(ok.sum()), np.ones(ok.sum(), np.int8), None, None)
            )
        return out


def test_homography_benchmark(tmp_path):
    rng = np.random.default_rng(0)
    image = S.make_pair(3, H=240, W=320)["image0"]
    _hpatches(tmp_path / "hp", "v_synth", image, [_random_homography(rng, 240, 320) for _ in range(2)])
    pairs = HB.load_pairs(tmp_path / "hp")
    assert [p.name for p in pairs] == ["v_synth/1-2", "v_synth/1-3"]
    exact, _ = run_benchmark("hpatches", pairs, GroundTruthHomographyMatcher())
    assert exact["auc3"] >= 99 and exact["mma1"] == 100
    rc, res = _run_cli(
        ["--bench", "hpatches", "--data-root", str(tmp_path / "hp"), "--matcher", "sift"], tmp_path / "h.json"
    )
    assert rc == 0 and res["n_pairs"] == 2 and res["mma3"] > 50 and res["auc10"] > 30


# ---------------------------------------------------------------------------------------------- errors
def _expect_error(capsys, args, *needles):
    assert eval_cli.main(args) == 2
    err = capsys.readouterr().err
    for needle in needles:
        assert needle in err, err
    assert "Traceback" not in err


def test_dataset_errors_name_the_file(roots, tmp_path, capsys):
    md = tmp_path / "md"
    shutil.copytree(roots / "md", md)
    first = np.load(md / "0015_0.1_0.3.npz", allow_pickle=True)["image_paths"][0]
    os.remove(md / first)
    _expect_error(
        capsys, ["--bench", "megadepth1500", "--data-root", str(md), "--matcher", "sift"], first, "Expected layout"
    )
    np.savez(md / "0022_0.1_0.3.npz", image_paths=np.array(["x.jpg"]))
    _expect_error(
        capsys,
        ["--bench", "megadepth1500", "--data-root", str(md), "--matcher", "sift"],
        "0022_0.1_0.3.npz",
        "missing keys",
    )
    _expect_error(
        capsys,
        ["--bench", "scannet1500", "--data-root", str(tmp_path / "none"), "--matcher", "sift"],
        "test.npz",
        "not found",
    )
    _expect_error(
        capsys, ["--bench", "aerialmega", "--data-root", str(tmp_path), "--matcher", "sift"], "aerial_megadepth_test"
    )
    (tmp_path / "hp" / "s").mkdir(parents=True)
    _expect_error(capsys, ["--bench", "hpatches", "--data-root", str(tmp_path / "hp"), "--matcher", "sift"], "1.ppm")


def test_spider_refuses_random_weights(roots, capsys):
    _expect_error(
        capsys, ["--bench", "scannet1500", "--data-root", str(roots / "sn")], "needs --weights", "--random-weights"
    )


def test_refuses_more_devices_than_the_process_has(roots, capsys):
    args = ["--bench", "scannet1500", "--data-root", str(roots / "sn"), "--matcher", "sift", "--devices", "64"]
    _expect_error(capsys, args, "--devices 64", "devices")


# ---------------------------------------------------------------------------------------------- real data
def _find(*names) -> Path:
    """The folder holding all ``names`` among the known install locations, or skip."""
    base = Path(os.environ.get("SPIDER_TEST_DATA", "/nonexistent"))
    candidates = [base / "opencv-doc/usr/share/doc/opencv-doc/examples/data", base / "scikit-image/skimage/data"]
    candidates += [Path("/usr/share/doc/opencv-doc/examples/data")]
    try:
        import skimage.data

        candidates.append(Path(skimage.data.__file__).parent)
    except ImportError:
        pass
    for c in candidates:
        if all((c / n).is_file() for n in names):
            return c
    pytest.skip(f"{names} not installed (Debian opencv-doc / PyPI scikit-image; see REAL_DATA.md)")


def _graf_homography(d: Path) -> np.ndarray:
    """``H13`` (graf1 pixels -> graf3 pixels). The FileStorage must outlive the node it is read through."""
    fs = cv2.FileStorage(str(d / "H1to3p.xml"), cv2.FILE_STORAGE_READ)
    H13 = fs.getNode("H13").mat()
    fs.release()
    return H13


def test_graf_homography_real(tmp_path):
    """graf 1 -> 3 (Oxford affine set, Debian opencv-doc) as an HPatches-style sequence, SIFT baseline."""
    d = _find("graf1.png", "graf3.png", "H1to3p.xml")
    H13 = _graf_homography(d)
    seq = tmp_path / "hp" / "graf"
    seq.mkdir(parents=True)
    shutil.copy(d / "graf1.png", seq / "1.png")
    shutil.copy(d / "graf3.png", seq / "2.png")
    np.savetxt(seq / "H_1_2", H13)
    pairs = HB.load_pairs(tmp_path / "hp")
    assert isinstance(pairs[0], HomographyPair)
    summary, rows = run_benchmark("hpatches", pairs, SiftPairMatcher())
    # REAL_DATA.md: SIFT (ratio 0.8) gets MMA@3 = 0.58 and a 3.5 px corner error on this pair.
    assert summary["mma3"] > 45 and rows[0]["corner_error"] < 10, rows


def test_motorcycle_stereo_pose_real(tmp_path):
    """Middlebury 2014 motorcycle (scikit-image): rectified, K0 != K1 (cx differs by doffs), R = I."""
    d = _find("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")
    f, cx, cy, doffs, B = 994.978, 311.193, 254.877, 31.086, 0.193001
    K0 = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    K1 = K0.copy()
    K1[0, 2] += doffs
    T = np.c_[np.eye(3), [-B, 0, 0]]
    pair = PosePair("motorcycle", str(d / "motorcycle_left.png"), str(d / "motorcycle_right.png"), K0, K1, T)
    summary, rows = run_pose([pair], SiftPairMatcher())
    # Official protocol (RANSAC, 0.5 px): ~0.6 deg translation error on average, 1.3 deg at worst.
    assert rows[0]["e_pose_max"] < 3.0 and summary["auc5"] > 60, (summary, rows)


def test_gt_consistency_graf_warp():
    """The loader's convention check: graf1 warped by H13 correlates with graf3 (NCC > 0.8)."""
    d = _find("graf1.png", "graf3.png", "H1to3p.xml")
    H13 = _graf_homography(d)
    g1, g3 = (cv2.imread(str(d / n), cv2.IMREAD_GRAYSCALE).astype(np.float32) for n in ("graf1.png", "graf3.png"))
    warped = cv2.warpPerspective(g1, H13, g3.shape[::-1])
    mask = cv2.warpPerspective(np.ones_like(g1), H13, g3.shape[::-1]) > 0.5
    a, b = warped[mask] - warped[mask].mean(), g3[mask] - g3[mask].mean()
    assert float(np.dot(a, b) / np.sqrt(np.dot(a, a) * np.dot(b, b))) > 0.8
