"""The training data pipeline: exact geometry of the transforms, the three sources, bad files, mixing,
per-process sharding, determinism and iterator-state round trips. Tiny renders (48x64) only."""

from __future__ import annotations

import logging
import os

import cv2
import numpy as np
import pytest

from spider_jax.data import schema
from spider_jax.data import transforms as T
from spider_jax.data.pipeline import DataConfig, SourceConfig, describe, index_stream, make_dataset
from spider_jax.data.sources import GenericPairs, MegaDepthPairs, SampleError
from spider_jax.data.synthetic import make_pair
from spider_jax.geometry.gt import get_gt_warp

H, W = 48, 64


@pytest.fixture(scope="module")
def pairs():
    return [make_pair(i, H, W, seed=5) for i in range(3)]


def _warp(d0, d1, T0, T1, K0, K1):
    """Full-resolution GT warp of view 0 into view 1 (numpy in, numpy out)."""
    args = [np.asarray(a, np.float32)[None] for a in (d0, d1, T0, T1, K0, K1)]
    x1, prob = get_gt_warp(*args, d0.shape[0], d0.shape[1])
    return np.asarray(x1[0]), np.asarray(prob[0])


def _view(p, v):
    return p["image" + v], p["depth" + v], p["K" + v], p["cam2world" + v]


# ---------------------------------------------------------------- transforms


def test_rotate90_is_an_exact_camera_roll(pairs):
    p = pairs[0]
    img, depth, K, T0 = _view(p, "0")
    x1, prob = _warp(depth, p["depth1"], T0, p["cam2world1"], K, p["K1"])
    r_img, r_depth, r_K, r_T = T.rotate90(img, depth, K, T0)
    assert r_img.shape == (W, H, 3) and np.linalg.det(r_T[:3, :3]) == pytest.approx(1.0)
    rx1, rprob = _warp(r_depth, p["depth1"], r_T, p["cam2world1"], r_K, p["K1"])
    # Pixel (u, v) of the original is pixel (v, W - 1 - u) of the rotation: the warps are np.rot90 of each other.
    np.testing.assert_array_equal(rprob, np.rot90(prob))
    both = (rprob > 0) & (np.rot90(prob) > 0)
    assert both.mean() > 0.3
    np.testing.assert_allclose(rx1[both], np.rot90(x1)[both], atol=1e-4)


def _photometric_error(ex, K0):
    """Mean |img0 - img1(warp)| over covisible pixels, with ``K0`` as view 0's intrinsics."""
    x1, prob = _warp(ex["depth0"], ex["depth1"], ex["cam2world0"], ex["cam2world1"], K0, ex["K1"])
    h, w = prob.shape
    map_x = ((x1[..., 0] + 1) * w / 2 - 0.5).astype(np.float32)
    map_y = ((x1[..., 1] + 1) * h / 2 - 0.5).astype(np.float32)
    warped = cv2.remap(ex["img1"], map_x, map_y, cv2.INTER_LINEAR)
    return np.abs(warped - ex["img0"])[prob > 0].mean()


@pytest.mark.parametrize("size_hw", [(32, 32), (16, 48), (48, 16)])
def test_crop_resize_keeps_intrinsics_exact(pairs, size_hw):
    rec = _record(pairs[1])
    ex = T.make_example(rec, size_hw, np.random.default_rng(0))
    assert ex["img0"].shape == (*size_hw, 3) and ex["depth1"].shape == size_hw
    right = _photometric_error(ex, ex["K0"])
    shifted = ex["K0"].copy()
    shifted[0, 2] += 1.5  # a 1.5 px error in the principal point must be visible
    assert right < 0.8 * _photometric_error(ex, shifted)


def test_color_jitter_range_and_identity():
    img = np.random.default_rng(0).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    out = T.color_jitter(img, np.random.default_rng(1), (0.5, 0.5, 0.5, 0.1))
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1 and not np.allclose(out, img / 255)
    np.testing.assert_allclose(T.color_jitter(img, np.random.default_rng(1), (0, 0, 0, 0)), img / 255, atol=1e-6)


def test_schema_names_the_bad_key(pairs):
    ex = T.make_example(_record(pairs[0]), (32, 32), np.random.default_rng(0), n_corres=64)
    assert schema.validate(ex, batched=False) == {"H": 32, "W": 32, "N": 64}
    with pytest.raises(ValueError, match="depth1"):
        schema.validate({**ex, "depth1": ex["depth1"].astype(np.float64)}, batched=False)


# ---------------------------------------------------------------- sources


def _record(p):
    return {**{k: p[k] for k in schema.RECORD_KEYS}, "name": "test"}


def _write_view(stem, p, v, depth_ext=".npy"):
    os.makedirs(os.path.dirname(stem), exist_ok=True)
    cv2.imwrite(stem + ".jpg", cv2.cvtColor(p["image" + v], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
    np.savez(stem + ".npz", intrinsics=p["K" + v], cam2world=p["cam2world" + v], depth_scale=1e-3)
    if depth_ext == ".png":
        cv2.imwrite(stem + ".png", np.round(p["depth" + v] / 1e-3).astype(np.uint16))
    elif depth_ext == ".exr":
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"Y": p["depth" + v]}) as f:
            f.write(stem + ".exr")
    else:
        np.save(stem + ".npy", p["depth" + v])


def _generic_layout(root, pairs, depth_ext=".npy"):
    lines = ["# image 0, image 1"]
    for i, p in enumerate(pairs):
        for v in ("0", "1"):
            _write_view(os.path.join(root, f"seq{i}", f"im{v}"), p, v, depth_ext)
        lines.append(f"seq{i}/im0.jpg seq{i}/im1.jpg")
    (root / "pairs.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("depth_ext", [".npy", ".png"])
def test_generic_layout_round_trip(tmp_path, pairs, depth_ext):
    _generic_layout(tmp_path, pairs, depth_ext)
    src = GenericPairs(str(tmp_path))
    assert len(src) == 3 and "pairs=3" in repr(src)
    rec = src[1]
    np.testing.assert_allclose(rec["depth1"], pairs[1]["depth1"], atol=6e-4)  # png: millimetres
    np.testing.assert_array_equal(rec["K0"], pairs[1]["K0"])
    err = np.abs(rec["image0"].astype(int) - pairs[1]["image0"]).mean()
    assert err < 12 and err < np.abs(rec["image0"][..., ::-1].astype(int) - pairs[1]["image0"]).mean()  # RGB, JPEG


def test_megadepth_layout(tmp_path, pairs):
    scenes = np.array(["0001 0", "0015 0"])
    images = np.array(["a", "b", "c"])
    for p, scene in zip(pairs[:2], ("0001/0", "0015/0")):
        for name, v in (("a", "0"), ("b", "1")):
            _write_view(str(tmp_path / scene / name), p, v, ".exr" if _has_openexr() else ".npy")
    fields = [("scene_id", "i8"), ("im1_id", "i8"), ("im2_id", "i8"), ("score", "f8")]
    rows = np.array([(0, 0, 1, 0.5), (1, 0, 1, 0.7), (0, 1, 0, 0.1)], dtype=fields)
    np.savez(tmp_path / "all_metadata.npz", scenes=scenes, images=images, pairs=rows)
    src = MegaDepthPairs(str(tmp_path))  # drops scene 0015 (a MegaDepth-1500 test scene)
    assert len(src) == 2
    np.testing.assert_allclose(src[0]["depth0"], pairs[0]["depth0"], atol=1e-6)
    np.testing.assert_allclose(src[1]["cam2world0"], pairs[0]["cam2world1"])
    assert len(MegaDepthPairs(str(tmp_path), exclude_scenes=(), min_score=0.3)) == 2


def _has_openexr():
    try:
        import OpenEXR  # noqa: F401
    except ImportError:
        return False
    return True


def _bad_layout(tmp_path, pairs):
    _generic_layout(tmp_path, pairs)
    (tmp_path / "seq0" / "im1.jpg").write_bytes(b"not a jpeg")
    os.remove(tmp_path / "seq1" / "im0.npy")
    return DataConfig(
        sources=(SourceConfig("generic", root=str(tmp_path)),), batch_size=1, resolutions=((32, 32),), num_threads=1
    )


def test_bad_files_are_skipped_with_their_path(tmp_path, pairs, caplog):
    cfg = _bad_layout(tmp_path, pairs)
    with caplog.at_level(logging.WARNING):
        batches = [next(it) for it in [iter(make_dataset(cfg, 0, 1))] for _ in range(3)]
    assert all(schema.validate(b, batched=True)["H"] == 32 for b in batches)
    text = caplog.text
    assert "seq0/im1.jpg" in text and "corrupt" in text
    assert "seq1/im0{.exr,.npy,.png}: depth file is missing" in text


def test_bad_files_raise_when_asked(tmp_path, pairs):
    cfg = _bad_layout(tmp_path, pairs)
    cfg = DataConfig(**{**cfg.__dict__, "on_error": "raise"})
    it = iter(make_dataset(cfg, 0, 1))
    with pytest.raises(SampleError, match=r"seq(0/im1\.jpg: image file is corrupt|1/im0\{.*: depth file is missing)"):
        for _ in range(3):
            next(it)


# ---------------------------------------------------------------- pipeline


def _synthetic_cfg(**kw):
    base = dict(
        sources=(SourceConfig("synthetic", length=4, seed=5, render_hw=(H, W), cache=True),),
        batch_size=2,
        resolutions=((32, 32), (32, 48)),
        p_portrait=0.5,
        jitter=(0.3, 0.3, 0.3, 0.05),
        n_corres=32,
        num_threads=1,
    )
    return DataConfig(**{**base, **kw})


def test_index_stream_mixing_and_process_sharding():
    cfg = _synthetic_cfg(sources=(SourceConfig("synthetic", weight=3.0), SourceConfig("synthetic", weight=1.0)))
    mixed = [index_stream(cfg, [40, 40], 0, 1)[i] for i in range(400)]
    frac = np.mean([k == 0 for k, _ in mixed])
    assert frac == pytest.approx(0.75, abs=0.02)
    one = _synthetic_cfg()
    shards = [{index_stream(one, [40], p, 2)[i] for i in range(20)} for p in (0, 1)]
    assert not shards[0] & shards[1]  # one epoch, split between the two processes
    assert shards[0] | shards[1] == {(0, i) for i in range(40)}


def test_pipeline_is_deterministic_and_resumes_exactly():
    cfg = _synthetic_cfg()
    it = iter(make_dataset(cfg, 0, 1))
    first = [next(it) for _ in range(3)]
    state = it.get_state()
    later = [next(it) for _ in range(2)]
    again = iter(make_dataset(cfg, 0, 1))
    for a, b in zip(first, [next(again) for _ in range(3)]):
        assert all(np.array_equal(a[k], b[k]) for k in a)
    resumed = iter(make_dataset(cfg, 0, 1))
    resumed.set_state(state)
    for a, b in zip(later, [next(resumed) for _ in range(2)]):
        assert all(np.array_equal(a[k], b[k]) for k in a)
    sizes = {schema.validate(b, batched=True)["H"] for b in first + later}
    assert sizes <= {32, 48}  # one aspect bucket per batch, either orientation
    assert describe(cfg) == describe(_synthetic_cfg(num_threads=2)) != describe(_synthetic_cfg(seed=1))


def test_sample_error_names_path():
    err = SampleError("/x/y.jpg", "image file is missing")
    assert err.path == "/x/y.jpg" and "/x/y.jpg" in str(err)
