"""The benchmark files in the forms their owners distribute (spider_jax.io): LoFTR's MegaDepth-1500
scene info as a bare pickle of a dict written by numpy 1.x, zip ``.npz`` archives (ScanNet-1500, Aerial,
dust3r), and the allow-listed unpickler that refuses files which would run code.

Real files: set ``SPIDER_LOFTR_ASSETS`` to LoFTR's ``assets/`` folder (zju3dv/LoFTR) to also read the
five real scene-info files and ScanNet's ``test.npz`` / ``intrinsics.npz`` (skipped otherwise)."""

from __future__ import annotations

import importlib
import os
import pickle
import pickletools
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from spider_jax.eval import megadepth, scannet
from spider_jax.eval.common import DatasetError, load_npz
from spider_jax.io import FileFormatError, UnsafePickleError, load_arrays, save_pickled_dict
from spider_jax.testing import layouts as L

eval_cli = importlib.import_module("eval")
H, W, N = 96, 128, 3


def loftr_scene_info(zip_path) -> dict:
    """A synthetic scene file in LoFTR's exact form: object arrays ``image_paths`` / ``depth_paths`` /
    ``intrinsics`` / ``poses`` with ``None`` for images no pair uses (as in the real files: 1984 of
    2429 in 0015_0.1_0.3), and ``pair_infos`` a *list* of ``(array([i0, i1]), float64, array[4])``."""
    with np.load(zip_path, allow_pickle=True) as f:  # our own trusted test file
        src = {k: f[k] for k in f.files}
    n = len(src["image_paths"])
    out = {}
    for key in ("image_paths", "depth_paths", "intrinsics", "poses"):
        a = np.empty(n + 1, dtype=object)
        a[0] = None  # an unused image first, so every index shifts by one
        for i in range(n):
            a[i + 1] = src[key][i]
        out[key] = a
    out["pair_infos"] = [
        (np.array([int(p[0][0]) + 1, int(p[0][1]) + 1]), np.float64(p[1]), np.array([1.0, 2.0, 3.0, 4.0]))
        for p in src["pair_infos"]
    ]
    return out


def to_loftr_layout(root: Path) -> None:
    """Rewrite every scene file of a synthetic MegaDepth-1500 layout as LoFTR distributes it (numpy 1.x
    protocol-4 pickles of a dict), under ``megadepth_test_1500_scene_info/``."""
    for scene in megadepth.SCENES:
        info = loftr_scene_info(root / f"{scene}.npz")
        os.remove(root / f"{scene}.npz")
        save_pickled_dict(root / "megadepth_test_1500_scene_info" / f"{scene}.npz", info)


class Payload:
    """A pickle that runs a shell command when loaded (as a hostile scene file would)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _globals(data: bytes) -> set[tuple[str, str]]:
    """The (module, name) pairs a protocol-4 pickle resolves (STACK_GLOBAL after two strings, memo-aware)."""
    found, strings, memo = set(), [], {}
    for op, arg, _ in pickletools.genops(data):
        if op.name in ("SHORT_BINUNICODE", "BINUNICODE"):
            strings.append(arg)
        elif op.name == "MEMOIZE":
            memo[len(memo)] = strings[-1] if strings else None
        elif op.name in ("BINGET", "LONG_BINGET"):
            strings.append(memo.get(arg))
        elif op.name == "STACK_GLOBAL":
            found.add((strings[-2], strings[-1]))
    return found


@pytest.fixture(scope="module")
def md(tmp_path_factory):
    root = tmp_path_factory.mktemp("md") / "zip"
    L.write_megadepth1500_layout(str(root), N, H=H, W=W, seed=0)
    return root


# ---------------------------------------------------------------------------------------------- forms
@pytest.mark.parametrize("protocol", [2, 4])
def test_pickled_dict_with_numpy1_names(tmp_path, protocol):
    info = {"intrinsics": np.array([np.eye(3), None], dtype=object), "pair_infos": [(np.array([0, 1]), 0.5)]}
    info["scores"] = np.float64(0.25)
    path = save_pickled_dict(tmp_path / "scene.npz", info, protocol=protocol)
    data = Path(path).read_bytes()
    assert b"numpy.core.multiarray" in data and b"numpy._core" not in data
    assert data[:2] == bytes([0x80, protocol])
    if protocol == 4:  # the globals (and protocol) of LoFTR's real 0015_0.1_0.3.npz, read off that file
        assert _globals(data) == {
            ("numpy", "dtype"),
            ("numpy", "ndarray"),
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "scalar"),
        }
    assert (
        save_pickled_dict(tmp_path / "again.npz", info, protocol=protocol)
        and data == (tmp_path / "again.npz").read_bytes()
    )
    # numpy hands back the dict itself: `with np.load(...)` (the old loader) cannot work on such files
    assert isinstance(np.load(path, allow_pickle=True), dict)
    got = load_arrays(path)
    assert pickle.dumps(got, protocol=4) == pickle.dumps(np.load(path, allow_pickle=True), protocol=4)
    assert got["intrinsics"][1] is None and np.array_equal(got["intrinsics"][0], np.eye(3))


def test_zip_npz_with_object_and_plain_members(tmp_path):
    np.savez(tmp_path / "a.npz", names=np.array(["x", None], dtype=object), pose=np.eye(4), idx=np.arange(3))
    got = load_arrays(tmp_path / "a.npz")
    assert list(got["names"]) == ["x", None] and np.array_equal(got["pose"], np.eye(4)) and got["idx"].sum() == 3
    rec = np.array([(0, 1, 2, 0.5)], dtype=[("scene_id", "i4"), ("im1_id", "i4"), ("im2_id", "i4"), ("score", "f4")])
    np.savez(tmp_path / "dust3r.npz", scenes=np.array(["0001 0"]), images=np.array(["a", "b", "c"]), pairs=rec)
    got = load_arrays(tmp_path / "dust3r.npz")  # dust3r's all_metadata.npz: structured pairs, str arrays
    assert got["pairs"]["im2_id"][0] == 2 and got["scenes"][0] == "0001 0"


def test_megadepth_pickled_and_zip_forms_agree(md, tmp_path):
    loftr = tmp_path / "loftr"
    shutil.copytree(md, loftr)
    to_loftr_layout(loftr)
    assert not (loftr / "0015_0.1_0.3.npz").exists()
    assert b"numpy.core.multiarray" in (loftr / "megadepth_test_1500_scene_info" / "0015_0.1_0.3.npz").read_bytes()
    a, b = megadepth.load_pairs(md), megadepth.load_pairs(loftr)
    assert [p.name for p in a] == [p.name for p in b] and len(a) == N
    for p, q in zip(a, b):
        assert os.path.relpath(p.image0, md) == os.path.relpath(q.image0, loftr)
        assert np.array_equal(p.K0, q.K0) and np.array_equal(p.K1, q.K1) and np.array_equal(p.T_0to1, q.T_0to1)


def test_scannet_real_dtypes_and_loftr_intrinsics(tmp_path):
    """``name`` is uint16 in the real ``test.npz``; scenes without ``intrinsic_color.txt`` use LoFTR's
    ``intrinsics.npz`` (one 3x3 per scene)."""
    root = tmp_path / "sn"
    L.write_scannet1500_layout(str(root), 2, H=H, W=W, seed=0)
    with np.load(root / "test.npz") as f:
        name, rel = f["name"], f["rel_pose"]
    np.savez(root / "test.npz", name=name.astype(np.uint16), rel_pose=rel)
    ref = scannet.load_pairs(root)
    Ks = {}
    for p in ref:
        scene = p.name.split("/")[0]
        Ks[scene] = p.K0
        os.remove(root / "scannet_test_1500" / scene / "intrinsic" / "intrinsic_color.txt")
    np.savez(root / "intrinsics.npz", **Ks)
    got = scannet.load_pairs(root)
    assert [p.name for p in got] == [p.name for p in ref] == ["scene0707_00/0-15", "scene0708_00/0-15"]
    assert all(np.array_equal(p.K0, q.K0) and np.array_equal(p.T_0to1, q.T_0to1) for p, q in zip(got, ref))


# ---------------------------------------------------------------------------------------------- safety
@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_hostile_pickle_is_refused_without_running(tmp_path, protocol):
    marker = tmp_path / "pwned"
    path = tmp_path / "0015_0.1_0.3.npz"
    path.write_bytes(pickle.dumps({"image_paths": np.array(["a"]), "pair_infos": [Payload(marker)]}, protocol))
    with pytest.raises(UnsafePickleError) as e:
        load_arrays(path)
    msg = str(e.value)
    assert str(path) in msg and "posix" in msg and "system" in msg and "nothing" in msg
    assert not marker.exists()


def test_hostile_object_member_of_a_zip_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    np.savez(tmp_path / "index.npz", scenes=np.array([Payload(marker)], dtype=object))
    with pytest.raises(UnsafePickleError, match=r"index\.npz\[scenes\.npy\].*posix"):
        load_arrays(tmp_path / "index.npz")
    assert not marker.exists()


def test_hostile_scene_info_through_eval_cli(md, tmp_path, capsys):
    """What a user downloading a poisoned scene-info file sees: exit 2, the file and the global named."""
    root = tmp_path / "md"
    shutil.copytree(md, root)
    marker = tmp_path / "pwned"
    (root / "0015_0.3_0.5.npz").write_bytes(pickle.dumps({"pair_infos": Payload(marker)}, protocol=4))
    rc = eval_cli.main(["--bench", "megadepth1500", "--data-root", str(root), "--matcher", "sift", "--out", "x.json"])
    err = capsys.readouterr().err
    assert rc == 2 and "0015_0.3_0.5.npz" in err and "posix system" in err and "Traceback" not in err
    assert not marker.exists()


def test_build_on_a_non_array_and_other_globals_are_refused(tmp_path):
    # set() then BUILD {'x': 1}: state may only be set on arrays and dtypes
    (tmp_path / "b.npz").write_bytes(b"\x80\x02cbuiltins\nset\n)R}X\x01\x00\x00\x00xK\x01sb.")
    with pytest.raises(UnsafePickleError, match="set state on set"):
        load_arrays(tmp_path / "b.npz")
    for module, name in (("builtins", "eval"), ("builtins", "getattr"), ("numpy", "load"), ("subprocess", "run")):
        (tmp_path / "g.npz").write_bytes(b"\x80\x02c" + f"{module}\n{name}\n".encode() + b")R.")
        with pytest.raises(UnsafePickleError, match=f"{module} {name}"):
            load_arrays(tmp_path / "g.npz")


def test_corrupt_and_wrong_files_name_the_file(tmp_path):
    (tmp_path / "trunc.npz").write_bytes(pickle.dumps({"a": np.arange(5)}, protocol=4)[:-20])
    (tmp_path / "list.npz").write_bytes(pickle.dumps([1, 2], protocol=4))
    (tmp_path / "zip.npz").write_bytes(b"PK\x03\x04garbage")
    for name, needle in (("trunc.npz", "corrupt"), ("list.npz", "not a dict"), ("zip.npz", "corrupt zip")):
        with pytest.raises(FileFormatError, match=needle):
            load_arrays(tmp_path / name)
        with pytest.raises(DatasetError, match=name):
            load_npz(tmp_path / name, ("a",), "LAYOUT")
    with zipfile.ZipFile(tmp_path / "ok.npz", "w") as zf:
        zf.writestr("a.npy", b"\x93NUMPY\x01\x00\x10\x00{'descr': 'zz'}\n")
    with pytest.raises(FileFormatError, match=r"ok\.npz\[a\.npy\]"):
        load_arrays(tmp_path / "ok.npz")


# ---------------------------------------------------------------------------------------------- real files
def _assets() -> Path:
    base = Path(os.environ.get("SPIDER_LOFTR_ASSETS", "/nonexistent"))
    if not (base / "megadepth_test_1500_scene_info" / "0015_0.1_0.3.npz").is_file():
        pytest.skip("set SPIDER_LOFTR_ASSETS to zju3dv/LoFTR's assets/ folder to read the real files")
    return base


def test_real_loftr_files(tmp_path):
    base = _assets()
    for scene in megadepth.SCENES:
        path = base / "megadepth_test_1500_scene_info" / f"{scene}.npz"
        assert b"numpy.core.multiarray" in path.read_bytes()[:256]
        info_bytes = path.read_bytes()
        written = save_pickled_dict(tmp_path / f"{scene}.npz", load_arrays(path))
        assert _globals(info_bytes) == _globals(Path(written).read_bytes())  # our writer names what LoFTR's do
        info = load_arrays(path)
        assert len(info["pair_infos"]) == 300 and info["intrinsics"].dtype == object
        pairs = megadepth._scene_pairs(base, scene)  # noqa: SLF001 (images are not part of the assets)
        assert len(pairs) == 300 and pairs[0].K0[2, 2] == 1
    sn = load_arrays(base / "scannet_test_1500" / "test.npz")
    assert sn["name"].shape == (1500, 4) and sn["rel_pose"].shape == (1500, 12)
    assert len(load_arrays(base / "scannet_test_1500" / "intrinsics.npz")) == 100


def test_training_index_is_read_safely(tmp_path):
    """dust3r's preprocessed MegaDepth index (spider_jax.data.sources.MegaDepthPairs) goes through the same
    reader: a zip with structured pairs loads, a poisoned one is refused before its payload runs."""
    from spider_jax.data.sources import MegaDepthPairs

    rec = np.array([(0, 0, 1, 0.5)], dtype=[("scene_id", "i4"), ("im1_id", "i4"), ("im2_id", "i4"), ("score", "f4")])
    np.savez(tmp_path / "all_metadata.npz", scenes=np.array(["0001 0"]), images=np.array(["a", "b"]), pairs=rec)
    assert len(MegaDepthPairs(str(tmp_path))) == 1
    marker = tmp_path / "pwned"
    np.savez(tmp_path / "bad.npz", scenes=np.array([Payload(marker)], dtype=object), images=np.array(["a"]), pairs=rec)
    with pytest.raises(UnsafePickleError, match="posix"):
        MegaDepthPairs(str(tmp_path), index="bad.npz")
    assert not marker.exists()
