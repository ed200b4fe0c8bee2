"""spider_jax.preprocess against the official resize (tests/data/functions.npz ``preprocess/*``, made with
Pillow 13.0.0), the MegaDepth and ScanNet image sizes at 512 and 1600, and the loader's error handling."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from PIL import Image

from spider_jax.preprocess import load_image, resize_image_with_intrinsics, resized_shape

FIXTURE = pathlib.Path(__file__).parent / "data" / "functions.npz"
CASES = ("200x133_to96", "103x71_to64", "120x160_to96")


@pytest.fixture(scope="module")
def fx():
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files if k.startswith("preprocess/")}


@pytest.mark.parametrize("case", CASES)
def test_resize_matches_official(fx, case):
    g = lambda k: fx[f"preprocess/{case}/{k}"]  # noqa: E731
    size = int(case.split("_to")[1])
    out = resize_image_with_intrinsics(g("original_uint8"), size, K=g("K_in"))
    assert out.img.dtype == np.float32
    np.testing.assert_allclose(out.img, g("img")[0].transpose(1, 2, 0), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(out.true_shape, g("true_shape")[0])
    np.testing.assert_allclose(out.K, g("K_out"), rtol=1e-12)


def test_resize_without_intrinsics(fx):
    out = resize_image_with_intrinsics(fx["preprocess/103x71_to64/original_uint8"], 64)
    assert out.K is None and out.img.shape == (32, 64, 3)
    assert -1.0 <= out.img.min() and out.img.max() <= 1.0


@pytest.mark.parametrize(
    "hw, size, expected",
    [
        ((1063, 1600), 512, (336, 512)),
        ((1063, 1600), 1600, (1056, 1600)),
        ((480, 640), 512, (384, 512)),
        ((480, 640), 1600, (1200, 1600)),
        ((10, 400), 512, (16, 512)),
    ],
)
def test_resized_shape_of_benchmark_images(hw, size, expected):
    assert resized_shape(*hw, size) == expected


def test_intrinsics_scale_per_axis():
    img = np.zeros((480, 640, 3), np.uint8)
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    out = resize_image_with_intrinsics(img, 1600, K)
    np.testing.assert_allclose(out.K, [[1250, 0, 800], [0, 1275, 600], [0, 0, 1]])
    assert K[0, 0] == 500.0  # the input is not modified


def test_load_image_inputs(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (7, 9, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    np.testing.assert_array_equal(load_image(tmp_path / "a.png"), rgb)
    np.testing.assert_array_equal(load_image(str(tmp_path / "a.png")), rgb)
    np.testing.assert_array_equal(load_image(rgb), rgb)
    gray = rgb[..., 0]
    for g in (gray, gray[..., None]):
        out = load_image(g)
        assert out.shape == (7, 9, 3)
        np.testing.assert_array_equal(out, np.repeat(gray[..., None], 3, -1))
    Image.fromarray(gray).save(tmp_path / "g.png")  # grayscale file -> RGB, as PIL .convert('RGB')
    assert load_image(tmp_path / "g.png").shape == (7, 9, 3)


def test_load_image_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_image(tmp_path / "missing.jpg")
    (tmp_path / "bad.jpg").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="cannot read"):
        load_image(tmp_path / "bad.jpg")
    with pytest.raises(ValueError, match="uint8"):
        load_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        load_image(np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(ValueError, match="shape"):
        load_image(np.zeros((2, 4, 4, 3), np.uint8))
