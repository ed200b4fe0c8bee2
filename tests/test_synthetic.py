"""The synthetic two-view generator: determinism, exact GT under get_gt_warp's conventions, and the
MegaDepth-1500 / ScanNet-1500 file layouts."""

from __future__ import annotations

import os

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from spider_jax.data import synthetic as S
from spider_jax.eval import megadepth
from spider_jax.geometry import gt as G
from spider_jax.geometry import pose as P
from spider_jax.geometry.coords import normalized_grid, opencv_to_colmap_intrinsics, to_pixel_coordinates
from spider_jax.ops.sampling import grid_sample
from spider_jax.testing import layouts as L

H, W = 96, 128
GEOM = ("depth0", "depth1", "cam2world0", "cam2world1", "K0", "K1")


@pytest.fixture(scope="module", params=[0, 1])
def pair(request):
    return S.make_pair(request.param, H=H, W=W)


def _batched(pair, keys=GEOM):
    return [pair[k][None] for k in keys]


def test_make_pair_is_deterministic_per_index():
    a, b, c = S.make_pair(5, H=24, W=32), S.make_pair(5, H=24, W=32), S.make_pair(6, H=24, W=32)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert not np.array_equal(a["image0"], c["image0"])
    assert not np.array_equal(a["image0"], S.make_pair(5, H=24, W=32, seed=1)["image0"])


def test_pair_types_and_conventions(pair):
    assert pair["image0"].shape == (H, W, 3) and pair["image0"].dtype == np.uint8
    assert pair["depth0"].shape == (H, W) and pair["depth0"].dtype == np.float32
    assert np.all(pair["depth0"] >= 0) and 0 < np.mean(pair["depth0"] > 0) < 1  # some sky, mostly surfaces
    for k in ("K0", "K1"):  # OpenCV: the image centre is at ((W - 1) / 2, (H - 1) / 2)
        assert abs(pair[k][0, 2] - (W - 1) / 2) < 0.03 * W and abs(pair[k][1, 2] - (H - 1) / 2) < 0.03 * H
    for k in ("cam2world0", "cam2world1"):
        R = pair[k][:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0
    baseline = np.linalg.norm(pair["cam2world0"][:3, 3] - pair["cam2world1"][:3, 3])
    assert 0.3 < baseline < 2.0
    assert pair["image0"].std() > 30  # textured


def test_gt_warp_reproduces_colours(pair):
    """Image 1 sampled at the GT warp of image 0 matches image 0 where covisible (flat albedo)."""
    x1, prob = G.get_gt_warp(*_batched(pair), H, W)
    warped = np.asarray(grid_sample(jnp.asarray(pair["image1"][None], jnp.float32), x1))[0]
    covisible = np.asarray(prob[0]) > 0
    assert covisible.mean() > 0.5
    image0 = pair["image0"].astype(np.float32)
    err = np.abs(warped - image0)[covisible].mean()
    no_warp = np.abs(pair["image1"].astype(np.float32) - image0)[covisible].mean()
    # The residual is resampling / texture aliasing at this small size (~2 at 512x384).
    assert err < 8 and err < 0.3 * no_warp, (err, no_warp)


def test_gt_warp_round_trip(pair):
    """Warping 0 -> 1 -> 0 with the two depth maps returns to the start (< 0.5 px on 99 % of pixels)."""
    x1, prob = G.get_gt_warp(*_batched(pair), H, W)
    R_1to0, t_1to0 = P.relative_pose_c2w(*map(jnp.asarray, _batched(pair, ("cam2world1", "cam2world0"))))
    K0c, K1c = (opencv_to_colmap_intrinsics(jnp.asarray(pair[k][None])) for k in ("K0", "K1"))
    x0_back, valid_back = G.warp_points(
        x1.reshape(1, -1, 2),
        jnp.asarray(pair["depth1"][None]),
        jnp.asarray(pair["depth0"][None]),
        R_1to0,
        t_1to0,
        K1c,
        K0c,
    )
    grid = normalized_grid(H, W).reshape(1, -1, 2)
    err_px = np.linalg.norm(
        np.asarray(to_pixel_coordinates(x0_back, H, W) - to_pixel_coordinates(grid, H, W)), axis=-1
    )[0]
    both = np.asarray(prob).ravel().astype(bool) & np.asarray(valid_back[0])
    assert both.mean() > 0.5
    assert np.median(err_px[both]) < 0.05 and np.quantile(err_px[both], 0.99) < 0.5


def _read_depth(path):
    if path.endswith(".npy"):
        return np.load(path)
    import h5py

    with h5py.File(path, "r") as f:
        return f["depth"][()]


def test_megadepth1500_layout(tmp_path):
    paths = L.write_megadepth1500_layout(str(tmp_path), n_pairs=2, H=24, W=32)
    assert [os.path.basename(p) for p in paths] == [f"{s}.npz" for s in megadepth.SCENES]
    scene = np.load(tmp_path / "0015_0.1_0.3.npz", allow_pickle=True)
    assert {"image_paths", "depth_paths", "intrinsics", "poses", "pair_infos"} <= set(scene.files)
    assert len(np.load(tmp_path / "0022_0.5_0.7.npz", allow_pickle=True)["pair_infos"]) == 0  # round-robin
    (idx0, idx1), overlap, _ = scene["pair_infos"][0]
    assert 0 < overlap <= 1
    pair = S.make_pair(0, H=24, W=32)
    assert scene["image_paths"][idx0].startswith("Undistorted_SfM/0015/images/")
    image = cv2.imread(str(tmp_path / scene["image_paths"][idx0]))
    assert image.shape == (24, 32, 3)
    err = np.abs(image[..., ::-1].astype(float) - pair["image0"]).mean()  # cv2 reads BGR
    assert err < 12 and err < np.abs(image.astype(float) - pair["image0"]).mean()  # jpg loss, channel order
    np.testing.assert_array_equal(_read_depth(str(tmp_path / scene["depth_paths"][idx1])), pair["depth1"])
    np.testing.assert_allclose(scene["intrinsics"][idx0], pair["K0"])
    # poses are world->cam: the benchmark's relative pose P1 P0^-1 is T_0to1.
    P0, P1 = scene["poses"][idx0], scene["poses"][idx1]
    np.testing.assert_allclose(
        P1 @ np.linalg.inv(P0), np.linalg.inv(pair["cam2world1"]) @ pair["cam2world0"], atol=1e-10
    )


def test_scannet1500_layout(tmp_path):
    L.write_scannet1500_layout(str(tmp_path), n_pairs=2, H=24, W=32)
    test = np.load(tmp_path / "test.npz")
    assert test["name"].shape == (2, 4) and test["rel_pose"].shape == (2, 12)
    scene_id, _, frame0, frame1 = test["name"][1]
    scene_dir = tmp_path / "scannet_test_1500" / f"scene0{scene_id}_00"
    for frame in (frame0, frame1):
        assert cv2.imread(str(scene_dir / "color" / f"{frame}.jpg")).shape == (24, 32, 3)
    # Parsed the way the benchmark parses it: whitespace-separated floats, one row per line.
    text = (scene_dir / "intrinsic" / "intrinsic_color.txt").read_text()
    K = np.stack([np.array([float(v) for v in row.split()]) for row in text.split("\n") if row])
    pair = S.make_pair(1, H=24, W=32, same_intrinsics=True)
    np.testing.assert_allclose(K[:3, :3], pair["K0"])
    np.testing.assert_allclose(pair["K0"], pair["K1"])
    T_gt = test["rel_pose"][1].reshape(3, 4)
    np.testing.assert_allclose(T_gt, (np.linalg.inv(pair["cam2world1"]) @ pair["cam2world0"])[:3], atol=1e-10)
    pose0 = np.loadtxt(scene_dir / "pose" / f"{frame0}.txt")
    np.testing.assert_allclose(pose0, pair["cam2world0"])
    depth_mm = cv2.imread(str(scene_dir / "depth" / f"{frame1}.png"), cv2.IMREAD_UNCHANGED)
    assert depth_mm.dtype == np.uint16
    np.testing.assert_allclose(depth_mm / 1000.0, pair["depth1"], atol=5e-4)
