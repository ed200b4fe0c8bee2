"""``python -m spider_jax.data.from_colmap``: a COLMAP model of a synthetic scene with exact depth becomes the
GenericPairs layout whose ground-truth warps are the scene's true ones (model in its own scale with COLMAP
MVS depth maps, or scaled by an arbitrary factor with metric depth); inconsistent depth and distorted
cameras are refused; ``train.py`` fine-tunes on the result. Tests that read a model skip without pycolmap."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from spider_jax.cli import from_colmap as from_colmap_cli
from spider_jax.data import from_colmap
from spider_jax.data.sources import GenericPairs, read_depth
from spider_jax.geometry.gt import get_gt_warp
from spider_jax.io import FileFormatError, read_colmap_array, write_colmap_array
from spider_jax.testing import scenes

try:
    import pycolmap
except ImportError:
    pycolmap = None

needs_pycolmap = pytest.mark.skipif(pycolmap is None, reason="pycolmap is not installed (pip install -e '.[sfm]')")

H, W, N_VIEWS = 96, 128, 5


@pytest.fixture(scope="module")
def scene():
    return scenes.make_multiview_scene(n_views=N_VIEWS, H=H, W=W, seed=0)


def write_model_with_points(model_dir, scene, scale=1.0, stride=6, camera="PINHOLE", extra=()):
    """The true model in COLMAP text format, world scaled by ``scale``, with 3D points: every ``stride``-th
    pixel of every view, seen by each other view where it projects inside and its depth agrees (1 %)."""
    n, K = len(scene.names), scene.K
    obs = [[] for _ in range(n)]  # per image: (x, y, point id), COLMAP pixel coordinates
    points = []  # (xyz, [(image index, point2D index)])
    ys, xs = np.mgrid[stride // 2 : H : stride, stride // 2 : W : stride]
    for k in range(n):
        z = scene.depths[k][ys, xs]
        ok = z > 0
        u, v, z = xs[ok].astype(np.float64), ys[ok].astype(np.float64), z[ok].astype(np.float64)
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
        world = cam @ scene.cam2world[k][:3, :3].T + scene.cam2world[k][:3, 3]
        seen = {k: np.stack([u, v], -1)}
        for m in range(n):
            if m == k:
                continue
            w2c = np.linalg.inv(scene.cam2world[m])
            c = world @ w2c[:3, :3].T + w2c[:3, 3]
            uv = c[:, :2] / c[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            col, row = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            inside = (c[:, 2] > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
            d = np.zeros(len(c))
            d[inside] = scene.depths[m][row[inside], col[inside]]
            vis = inside & (np.abs(d - c[:, 2]) < 0.01 * c[:, 2])
            seen[m] = np.where(vis[:, None], uv, np.nan)
        for p in range(len(world)):
            track = []
            for m, uv in seen.items():
                if np.isfinite(uv[p, 0]):
                    track.append((m, len(obs[m])))
                    obs[m].append((float(uv[p, 0]) + 0.5, float(uv[p, 1]) + 0.5, len(points) + 1))
            points.append((world[p] * scale, track))
    os.makedirs(model_dir, exist_ok=True)
    fx, fy, cx, cy = scenes.colmap_params(K)
    params = {"PINHOLE": (fx, fy, cx, cy), "SIMPLE_RADIAL": (fx, cx, cy), "OPENCV": (fx, fy, cx, cy)}[camera]
    params = params + tuple(extra)
    with open(os.path.join(model_dir, "cameras.txt"), "w") as f:
        f.write(f"1 {camera} {W} {H} {' '.join(repr(float(p)) for p in params)}\n")
    with open(os.path.join(model_dir, "images.txt"), "w") as f:
        for k, (name, T) in enumerate(zip(scene.names, scene.cam2world)):
            w2c = np.linalg.inv(T)
            q, t = scenes._quat_wxyz(w2c[:3, :3]), w2c[:3, 3] * scale
            f.write(f"{k + 1} {' '.join(repr(float(v)) for v in (*q, *t))} 1 {name}\n")
            f.write(" ".join(f"{x!r} {y!r} {i}" for x, y, i in obs[k]) + "\n")
    with open(os.path.join(model_dir, "points3D.txt"), "w") as f:
        for i, (xyz, track) in enumerate(points, 1):
            els = " ".join(f"{m + 1} {j}" for m, j in track)
            f.write(f"{i} {' '.join(repr(float(c)) for c in xyz)} 128 128 128 0.5 {els}\n")
    return model_dir


@pytest.fixture(scope="module")
def inputs(scene, tmp_path_factory):
    """Images, the true model (own scale, and scaled by 0.37) and the true depth as .npy and as COLMAP .bin."""
    root = tmp_path_factory.mktemp("colmap")
    images = str(root / "images")
    scenes.write_scene(scene, images)
    npy, mvs = root / "depth_npy", root / "stereo" / "depth_maps"
    npy.mkdir()
    mvs.mkdir(parents=True)
    for name, depth in zip(scene.names, scene.depths):
        np.save(npy / (os.path.splitext(name)[0] + ".npy"), depth)
        write_colmap_array(str(mvs / (name + ".geometric.bin")), depth)
    model = write_model_with_points(str(root / "sparse"), scene)
    scaled = write_model_with_points(str(root / "sparse_scaled"), scene, scale=0.37)
    return {"root": root, "images": images, "npy": str(npy), "mvs": str(mvs), "model": model, "scaled": scaled}


def warp_errors(scene, out):
    """Max / median px error and validity agreement of every pair's GT warp (at full size) against the truth."""
    src = GenericPairs(out)
    index = {n: i for i, n in enumerate(scene.names)}
    errs, agree = [], []
    for r in range(len(src)):
        rec = src[r]
        i, j = (index[os.path.basename(p)] for p in rec["name"].split())
        got = get_gt_warp(*(rec[k][None] for k in ("depth0", "depth1", "cam2world0", "cam2world1", "K0", "K1")), H, W)
        true = get_gt_warp(
            scene.depths[i][None],
            scene.depths[j][None],
            scene.cam2world[i][None],
            scene.cam2world[j][None],
            scene.K[None],
            scene.K[None],
            H,
            W,
        )
        valid = (np.asarray(got[1]) > 0) & (np.asarray(true[1]) > 0)
        assert valid.sum() > 0.1 * H * W
        px = (np.asarray(got[0]) - np.asarray(true[0])) * 0.5 * np.array([W, H])
        errs.append(np.linalg.norm(px, axis=-1)[valid])
        agree.append(np.mean(np.asarray(got[1]) == np.asarray(true[1])))
    e = np.concatenate(errs)
    return float(e.max()), float(np.median(e)), float(np.min(agree))


# ------------------------------------------------------------------------------------------------ tests


def test_colmap_array_roundtrip_and_layout(tmp_path):
    depth = np.random.default_rng(0).random((7, 5)).astype(np.float32)
    path = str(tmp_path / "a.png.geometric.bin")
    write_colmap_array(path, depth)
    raw = open(path, "rb").read()
    assert raw.startswith(b"5&7&1&")  # width & height & channels &, then row after row (column-major W x H)
    assert np.array_equal(np.frombuffer(raw[6:], "<f4").reshape(7, 5), depth)
    assert np.array_equal(read_colmap_array(path), depth)
    assert np.array_equal(read_depth(path), depth)
    normals = np.random.default_rng(1).random((4, 6, 3)).astype(np.float32)
    write_colmap_array(path, normals)
    assert np.array_equal(read_colmap_array(path), normals)
    with open(path, "wb") as f:
        f.write(b"5&7&1&" + b"\0" * 12)
    with pytest.raises(FileFormatError, match="5x7x1"):
        read_colmap_array(path)


def test_intrinsics_convention_and_distortion():
    K = from_colmap.opencv_intrinsics("PINHOLE", [100.0, 101.0, 64.0, 48.0])
    assert np.allclose(K, [[100, 0, 63.5], [0, 101, 47.5], [0, 0, 1]])
    assert np.allclose(from_colmap.opencv_intrinsics("SIMPLE_RADIAL", [100.0, 64.0, 48.0, 0.0])[0], [100, 0, 63.5])
    assert np.allclose(from_colmap.opencv_intrinsics("OPENCV", [1.0, 2.0, 3.0, 4.0, 0, 0, 0, 0])[1], [0, 2, 3.5])
    for model, params in (("SIMPLE_RADIAL", [100.0, 64.0, 48.0, 0.1]), ("OPENCV", [1, 1, 1, 1, 0, 0, 1e-3, 0])):
        with pytest.raises(from_colmap.ConversionError, match="non-zero distortion.*image_undistorter"):
            from_colmap.opencv_intrinsics(model, params, "a.png")
    with pytest.raises(from_colmap.ConversionError, match="OPENCV_FISHEYE of an image is not supported.*undistorter"):
        from_colmap.opencv_intrinsics("OPENCV_FISHEYE", [1, 1, 1, 1, 0, 0, 0, 0])


@needs_pycolmap
def test_mvs_depth_own_scale_gives_the_true_warp(scene, inputs, tmp_path, capsys):
    out = str(tmp_path / "root")
    argv = [inputs["model"], inputs["images"], "--depth", inputs["mvs"], "--out", out, "--max-overlap", "1"]
    assert from_colmap_cli.main(argv) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    summary = json.load(open(os.path.join(out, "from_colmap.json")))
    assert summary["depth_kind"] == "mvs" and summary["scale"] == 1.0 and printed["scale"] == 1.0
    assert abs(summary["measured_scale"] - 1) < 1e-3 and summary["scale_spread"] < 1e-3
    assert summary["written"] == N_VIEWS and summary["pairs"] == N_VIEWS * (N_VIEWS - 1) // 2
    worst, median, agree = warp_errors(scene, out)
    with capsys.disabled():
        print(f"MVS depth, own scale: warp error max {worst:.2e} px, median {median:.2e} px, agree {agree:.4f}")
    assert worst < 0.05 and median < 0.01 and agree > 0.99
    # the comparison sees a half-pixel convention error: COLMAP's principal point left unshifted
    shifted = str(tmp_path / "shifted")
    shutil.copytree(out, shifted)
    for name in scene.names:
        cam = os.path.join(shifted, "images", os.path.splitext(name)[0] + ".npz")
        with np.load(cam) as f:
            K, T = f["intrinsics"].copy(), f["cam2world"]
        K[:2, 2] += 0.5
        np.savez(cam, intrinsics=K, cam2world=T)
    worst, median, _ = warp_errors(scene, shifted)
    with capsys.disabled():
        print(f"principal point not shifted: warp error max {worst:.3f} px, median {median:.3f} px")
    assert median > 0.1 and worst > 0.3
    # the user's images are untouched copies; --out is refused unless --overwrite
    assert (
        open(os.path.join(out, "images", scene.names[0]), "rb").read()
        == open(os.path.join(inputs["images"], scene.names[0]), "rb").read()
    )
    assert from_colmap_cli.main(argv) == 2
    assert "an earlier from_colmap layout); pass --overwrite" in capsys.readouterr().err
    assert from_colmap_cli.main([*argv, "--overwrite", "--link", "symlink", "--max-overlap", "0.7"]) == 0
    assert os.path.islink(os.path.join(out, "images", scene.names[0]))
    views = from_colmap.read_model(inputs["model"])[0]
    assert all(p[3] <= 0.7 for p in from_colmap.covisible_pairs(views, 30, 0.1, 0.7))


@needs_pycolmap
def test_scaled_model_with_metric_depth_recovers_the_scale(scene, inputs, tmp_path):
    out = str(tmp_path / "root")
    s = from_colmap.convert(inputs["scaled"], inputs["images"], inputs["npy"], out, max_overlap=1.0, log=print)
    print(f"model x 0.37: scale {s['scale']:.6f} (true {1 / 0.37:.6f}), spread {s['scale_spread']:.2e}")
    assert s["depth_kind"] == "external" and abs(s["scale"] * 0.37 - 1) < 1e-3 and s["scale_spread"] < 1e-3
    worst, median, agree = warp_errors(scene, out)
    print(f"metric depth, model x 0.37: warp error max {worst:.2e} px, median {median:.2e} px, agree {agree:.4f}")
    assert worst < 0.05 and median < 0.01 and agree > 0.99
    # MVS depth maps of the unscaled model do not belong to the scaled one
    with pytest.raises(from_colmap.ConversionError, match="another model"):
        from_colmap.convert(inputs["scaled"], inputs["images"], inputs["mvs"], str(tmp_path / "b"), log=print)


@needs_pycolmap
@needs_pycolmap
@pytest.mark.parametrize("kind", ["file", "folder"])
def test_overwrite_never_replaces_a_foreign_path(inputs, tmp_path, capsys, kind):
    """--overwrite replaces only an earlier layout (its from_colmap.json); a user's folder or file is refused,
    before the model is read, and stays byte-identical."""
    out = tmp_path / "out"
    if kind == "file":
        out.write_bytes(b"notes\n")
    else:
        out.mkdir()
        (out / "pairs.txt").write_text("someone's pairs\n")
    before = out.read_bytes() if kind == "file" else (out / "pairs.txt").read_bytes()
    argv = [inputs["model"], inputs["images"], "--depth", inputs["mvs"], "--out", str(out), "--max-overlap", "1"]
    for extra in (["--overwrite"], []):
        assert from_colmap_cli.main([*argv, *extra]) == 2
        assert (out.read_bytes() if kind == "file" else (out / "pairs.txt").read_bytes()) == before
        assert kind == "file" or sorted(p.name for p in out.iterdir()) == ["pairs.txt"]
        assert "did not write" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_inconsistent_depth_and_distorted_camera_are_refused(scene, inputs, tmp_path):
    rnd = tmp_path / "random"
    rnd.mkdir()
    rng = np.random.default_rng(0)
    for name in scene.names:
        np.save(rnd / (os.path.splitext(name)[0] + ".npy"), rng.uniform(1, 10, (H, W)).astype(np.float32))
    with pytest.raises(from_colmap.ConversionError, match="do not agree.*spread"):
        from_colmap.convert(inputs["model"], inputs["images"], str(rnd), str(tmp_path / "a"), log=print)
    assert not os.path.exists(tmp_path / "a")
    with pytest.raises(from_colmap.ConversionError, match="min-points"):
        from_colmap.convert(inputs["model"], inputs["images"], inputs["npy"], str(tmp_path / "a"), min_points=10**6)
    distorted = write_model_with_points(str(tmp_path / "k1"), scene, stride=24, camera="SIMPLE_RADIAL", extra=(0.05,))
    assert (
        from_colmap_cli.main([distorted, inputs["images"], "--depth", inputs["npy"], "--out", str(tmp_path / "c")]) == 2
    )
    with pytest.raises(from_colmap.ConversionError, match="non-zero distortion.*image_undistorter"):
        from_colmap.read_model(distorted)
    zero = write_model_with_points(str(tmp_path / "radial0"), scene, stride=24, camera="SIMPLE_RADIAL", extra=(0.0,))
    assert np.allclose(from_colmap.read_model(zero)[0][0].K, scene.K)


TRAIN_STEPS = 24


@needs_pycolmap
@pytest.mark.slow  # a tiny warp-head compile + 24 steps: 650 s measured on 2 cores shared with other jobs
def test_train_py_fine_tunes_on_the_converted_layout(inputs, tmp_path):
    import train as cli

    out, workdir = str(tmp_path / "root"), str(tmp_path / "run")
    from_colmap.convert(inputs["scaled"], inputs["images"], inputs["npy"], out, max_overlap=1.0, max_pairs=2)
    argv = ["--config", "warp_head_tiny", "--workdir", workdir, "--steps", str(TRAIN_STEPS)]
    argv += ["data.sources.0.kind=generic", f"data.sources.0.root={out}", "data.on_error=raise"]
    argv += ["eval_pairs=0", "log_every=1", "ckpt_every=1000", "data.jitter=(0, 0, 0, 0)"]
    argv += ["optim.lr=3e-3", "optim.warmup_steps=3"]  # two pairs, no jitter: as tests/test_train.py
    assert cli.main(argv) == 0
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        rows = {r["step"]: r for r in map(json.loads, f) if r["split"] == "train"}
    losses = np.array([rows[s]["loss"] for s in range(1, TRAIN_STEPS + 1)])
    assert np.all(np.isfinite(losses))
    first, last = losses[:3].mean(), losses[-6:].mean()
    # step-to-step noise where the curve is flat (its last steps), floored at the spread seen over the first 10
    # steps of a 28-pair run at the config's lr (0.4): the fall must be far above either
    noise = max(losses[-8:].std(), 0.4)
    print(f"loss {first:.3f} -> {last:.3f} (first 3 / last 6 steps), noise {noise:.3f}: {np.round(losses, 2).tolist()}")
    assert last < first - 5 * noise and last < 0.5 * first, losses


@needs_pycolmap
def test_binary_model_as_calibrate_writes_it_gives_the_same_layout(inputs, tmp_path):
    binary = str(tmp_path / "sparse" / "0")  # calibrate.py's OUT/sparse/0 is a binary model
    os.makedirs(binary)
    pycolmap.Reconstruction(inputs["scaled"]).write_binary(binary)
    assert os.path.isfile(os.path.join(binary, "images.bin"))
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    sa = from_colmap.convert(inputs["scaled"], inputs["images"], inputs["npy"], a, log=print)
    sb = from_colmap.convert(binary, inputs["images"], inputs["npy"], b, log=print)
    assert open(os.path.join(a, "pairs.txt")).read() == open(os.path.join(b, "pairs.txt")).read()
    assert sa["scale"] == pytest.approx(sb["scale"], rel=1e-12) and sa["pairs"] == sb["pairs"] > 0
    for name in os.listdir(os.path.join(a, "images")):
        if name.endswith(".npz"):
            with np.load(os.path.join(a, "images", name)) as fa, np.load(os.path.join(b, "images", name)) as fb:
                assert np.allclose(fa["intrinsics"], fb["intrinsics"]) and np.allclose(fa["cam2world"], fb["cam2world"])
    with pytest.raises(from_colmap.ConversionError, match="would contain the input"):
        from_colmap.convert(binary, inputs["images"], inputs["npy"], str(tmp_path), overwrite=True)
