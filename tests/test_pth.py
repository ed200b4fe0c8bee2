"""Tests for the torch-free ``.pth`` reader/writer (spider_jax.convert.pth).

Hostile and malformed checkpoints are built here from raw pickle opcodes (``_op_*`` helpers), so they
exercise the reader independently of ``save_pth`` and nothing in them is ever executed.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import pickle
import struct
import zipfile
import zlib
from collections import OrderedDict
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest

from spider_jax.convert.pth import LazyTensor, PthError, iter_tensors, load_pth, save_pth

DATA = Path(__file__).parent / "data"
MICRO_PTH = DATA / "micro_spider_two.pth"


def _rule_weight(key: str, shape: list[int], kind: str) -> np.ndarray:
    """The fixture weight rule (micro.json['weight_rule'])."""
    rng = np.random.default_rng(zlib.crc32(key.encode("utf-8")))
    s = tuple(shape)
    if kind == "bn_count":
        return np.zeros(s, np.int64)
    draw = {
        "linear_w": lambda: rng.standard_normal(s) / np.sqrt(s[1]),
        "conv_w": lambda: rng.standard_normal(s) * np.sqrt(2 / (s[1] * s[2] * s[3])),
        "bias": lambda: rng.standard_normal(s) * 0.02,
        "norm_w": lambda: 1 + 0.1 * rng.standard_normal(s),
        "norm_b": lambda: rng.standard_normal(s) * 0.02,
        "bn_mean": lambda: rng.standard_normal(s) * 0.05,
        "bn_var": lambda: rng.uniform(0.5, 1.5, s),
        "param": lambda: rng.standard_normal(s) * 0.02,
    }[kind]
    return draw().astype(np.float32)


def test_micro_checkpoint_matches_manifest_and_weight_rule():
    meta = json.loads((DATA / "micro.json").read_text())
    ckpt = load_pth(MICRO_PTH)
    assert isinstance(ckpt["args"], argparse.Namespace)
    assert ckpt["args"].model.startswith("SPIDER_two(")
    model = ckpt["model"]
    assert list(model) == list(meta["manifest"])
    assert [k for k, _ in iter_tensors(model)] == list(meta["manifest"])
    for key, (shape, dtype) in meta["manifest"].items():
        arr = model[key]
        assert arr.shape == tuple(shape) and arr.dtype == np.dtype(dtype), key
        assert not arr.flags.writeable, key
        np.testing.assert_array_equal(arr, _rule_weight(key, shape, meta["kinds"][key]), err_msg=key)


def test_loaded_arrays_keep_the_mapping_alive():
    key = "patch_embed.proj.weight"
    arr = load_pth(MICRO_PTH)["model"][key]  # the checkpoint dict is dropped right away
    gc.collect()
    np.testing.assert_array_equal(arr, _rule_weight(key, list(arr.shape), "conv_w"))


def _sample_checkpoint() -> dict:
    rng = np.random.default_rng(0)
    w = rng.standard_normal((3, 5)).astype(np.float32)
    model = OrderedDict(
        f32=w,
        f16=rng.standard_normal((4,)).astype(np.float16),
        bf16=rng.standard_normal((2, 3)).astype(ml_dtypes.bfloat16),
        f64=rng.standard_normal((2, 2)),
        i64=np.arange(6, dtype=np.int64).reshape(2, 3),
        i32=np.array([-1, 2**31 - 1], np.int32),
        mask=np.array([True, False, True]),
        count=np.array(7, np.int64),
        empty=np.zeros((0, 4), np.float32),
        w_t=w.T,  # non-contiguous view: shares w's storage
        w_tied=w,  # the same object twice: one tied tensor
        w_row=w[1],  # storage offset
        w_rev=w[::-1],  # negative stride: torch cannot view it, so it is written as a copy
    )
    args = argparse.Namespace(model="SPIDER_two(enc_depth=2)", lr=1e-4, dims=[1, 2])
    return {"model": model, "args": args, "epoch": 3, "big_endian": np.arange(3, dtype=">i4")}


def _data_offsets(path: Path) -> dict[str, int]:
    """Member name -> absolute data offset, read from the zip local headers."""
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        out = {}
        for info in zf.infolist():
            f.seek(info.header_offset)
            name_len, extra_len = struct.unpack("<HH", f.read(30)[26:30])
            out[info.filename] = info.header_offset + 30 + name_len + extra_len
        return out


def _assert_same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape and a.dtype.newbyteorder("=") == b.dtype.newbyteorder("=")
    np.testing.assert_array_equal(a, b)


def test_round_trip_dtypes_views_sharing_and_namespace(tmp_path):
    src = _sample_checkpoint()
    save_pth(tmp_path / "a.pth", src)
    out = load_pth(tmp_path / "a.pth")
    assert out["epoch"] == 3 and out["args"] == src["args"]
    _assert_same(out["big_endian"], src["big_endian"])
    model = out["model"]
    assert list(model) == list(src["model"])
    for key, value in src["model"].items():
        _assert_same(model[key], value)
    assert model["w_tied"] is model["f32"]
    assert np.shares_memory(model["w_t"], model["f32"]) and np.shares_memory(model["w_row"], model["f32"])
    assert not np.shares_memory(model["w_rev"], model["f32"])
    members = [n for n in zipfile.ZipFile(tmp_path / "a.pth").namelist() if "/data/" in n]
    assert len(members) == 11  # 14 tensors: w_t, w_tied and w_row reuse f32's storage
    assert all(off % 64 == 0 for name, off in _data_offsets(tmp_path / "a.pth").items() if "/data/" in name)

    # Writing a loaded checkpoint back keeps its storages shared (no duplicated blobs).
    save_pth(tmp_path / "b.pth", out)
    again = load_pth(tmp_path / "b.pth")["model"]
    assert len([n for n in zipfile.ZipFile(tmp_path / "b.pth").namelist() if "/data/" in n]) == 11
    assert np.shares_memory(again["w_t"], again["f32"])
    _assert_same(again["w_t"], src["model"]["w_t"])


def test_lazy_tensor_is_materialised_once_while_writing(tmp_path):
    calls = []

    def make() -> np.ndarray:
        calls.append(1)
        return np.eye(2)

    lazy = LazyTensor((2, 2), np.float16, make)
    save_pth(tmp_path / "lazy.pth", {"w": lazy, "w_again": lazy})
    assert len(calls) == 1
    out = load_pth(tmp_path / "lazy.pth")
    _assert_same(out["w"], np.eye(2, dtype=np.float16))
    assert out["w_again"] is out["w"]
    with pytest.raises(ValueError, match="shape"):
        save_pth(tmp_path / "bad.pth", {"w": LazyTensor((3,), np.float32, make)})


def test_unsupported_dtype_is_refused(tmp_path):
    with pytest.raises(TypeError, match="dtype"):
        save_pth(tmp_path / "x.pth", {"s": np.array(["a"])})


def test_iter_tensors_walks_nested_dicts():
    a, b = np.zeros(1), np.ones(2)
    obj = {"model": {"a": a, "sub": OrderedDict(b=b)}, "args": argparse.Namespace(), "n": 1}
    assert [(k, v is a or v is b) for k, v in iter_tensors(obj)] == [("model.a", True), ("model.sub.b", True)]
    assert [k for k, _ in iter_tensors(obj["model"], prefix="m/")] == ["m/a", "m/sub.b"]


# --------------------------------------------------- hand-built pickles: torch's format, opcode by opcode


def _op_str(s: str) -> bytes:
    return pickle.BINUNICODE + struct.pack("<I", len(s.encode())) + s.encode()


def _op_int(n: int) -> bytes:
    return pickle.BININT + struct.pack("<i", n)


def _op_tuple(*items: bytes) -> bytes:
    return pickle.MARK + b"".join(items) + pickle.TUPLE


def _op_global(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


REBUILD_V2 = _op_global("torch._utils", "_rebuild_tensor_v2")


def _op_tensor_args(numel: int, offset: int, size: tuple, stride: tuple, key: str = "0") -> bytes:
    """The argument tuple ``(storage(key, FloatStorage, numel), offset, size, stride, False, {})``."""
    storage = (
        _op_tuple(
            _op_str("storage"),
            _op_global("torch", "FloatStorage"),
            _op_str(key),
            _op_str("cpu"),
            _op_int(numel),
        )
        + pickle.BINPERSID
    )
    hooks = _op_global("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE
    size_op, stride_op = _op_tuple(*map(_op_int, size)), _op_tuple(*map(_op_int, stride))
    return _op_tuple(storage, _op_int(offset), size_op, stride_op, pickle.NEWFALSE, hooks)


def _op_tensor(*args, **kwargs) -> bytes:
    """``torch._utils._rebuild_tensor_v2(*args)``, as torch.save writes a plain tensor."""
    return REBUILD_V2 + _op_tensor_args(*args, **kwargs) + pickle.REDUCE


def _op_checkpoint(value: bytes) -> bytes:
    """A protocol-2 pickle of ``{'w': value}``."""
    return pickle.PROTO + b"\x02" + pickle.EMPTY_DICT + _op_str("w") + value + pickle.SETITEM + pickle.STOP


def _write_zip(path: Path, pkl: bytes, blobs: dict[str, bytes] | None = None) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", pkl)
        for key, blob in (blobs or {}).items():
            zf.writestr(f"archive/data/{key}", blob)
    return path


BLOB = np.arange(6, dtype=np.float32).tobytes()


@pytest.mark.parametrize(
    "value, expect",
    [
        (_op_tensor(6, 1, (2, 2), (1, 2)), np.arange(6, dtype=np.float32)[1:5].reshape(2, 2, order="F")),
        (
            _op_global("torch._utils", "_rebuild_parameter")
            + _op_tuple(_op_tensor(6, 0, (6,), (1,)), pickle.NEWTRUE, pickle.EMPTY_DICT)
            + pickle.REDUCE,
            np.arange(6, dtype=np.float32),
        ),
        (
            _op_global("torch._tensor", "_rebuild_from_type_v2")
            + _op_tuple(REBUILD_V2, _op_global("torch", "Tensor"), _op_tensor_args(6, 5, (), ()), pickle.EMPTY_DICT)
            + pickle.REDUCE,
            np.array(5, np.float32),
        ),
    ],
    ids=["strided_view", "parameter", "from_type_v2"],
)
def test_hand_built_tensor_records(tmp_path, value, expect):
    out = load_pth(_write_zip(tmp_path / "t.pth", _op_checkpoint(value), {"0": BLOB}))
    _assert_same(out["w"], expect)


def _call(module: str, name: str, *args: str) -> bytes:
    return _op_checkpoint(_op_global(module, name) + _op_tuple(*map(_op_str, args)) + pickle.REDUCE)


class _Payload:
    """Pickles as a call of ``func(arg)``; only ever pickled here, never unpickled by pickle itself."""

    def __init__(self, func, arg):
        self.func, self.arg = func, arg

    def __reduce__(self):
        return self.func, (self.arg,)


HOSTILE = ["os.system", "builtins.eval", "posix.system/reduce", "builtins.eval/reduce"]


@pytest.mark.parametrize("kind", HOSTILE)
def test_hostile_globals_are_refused_without_running(tmp_path, kind):
    marker = tmp_path / "pwned"
    cmd, code = f"touch {marker}", f"open({str(marker)!r}, 'w')"
    pkl = {
        "os.system": _call("os", "system", cmd),
        "builtins.eval": _call("builtins", "eval", code),
        "posix.system/reduce": pickle.dumps({"model": _Payload(os.system, cmd)}, protocol=2),
        "builtins.eval/reduce": pickle.dumps({"model": _Payload(eval, code)}, protocol=4),
    }[kind]
    with pytest.raises(PthError, match=f"blocked global {kind.split('/')[0]} in evil.pth"):
        load_pth(_write_zip(tmp_path / "evil.pth", pkl))
    assert not marker.exists()


def test_state_on_allowed_class_and_other_codecs_are_refused(tmp_path):
    set_attr = (
        _op_global("argparse", "Namespace")
        + pickle.NONE
        + pickle.EMPTY_DICT
        + _op_str("pwned")
        + _op_int(1)
        + pickle.SETITEM
        + pickle.TUPLE2
        + pickle.BUILD
    )
    with pytest.raises(PthError, match="refusing to set state"):
        load_pth(_write_zip(tmp_path / "a.pth", _op_checkpoint(set_attr)))
    assert not hasattr(argparse.Namespace, "pwned")
    with pytest.raises(PthError, match="codec 'zlib'"):
        load_pth(_write_zip(tmp_path / "b.pth", _call("_codecs", "encode", "x", "zlib")))


# ---------------------------------------------------------------------------------------- bad files


def test_truncated_legacy_and_foreign_files(tmp_path):
    raw = MICRO_PTH.read_bytes()
    (tmp_path / "half.pth").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(PthError, match="truncated or corrupt zip"):
        load_pth(tmp_path / "half.pth")
    (tmp_path / "legacy.pth").write_bytes(pickle.dumps({"a": 1}, protocol=2))
    with pytest.raises(PthError, match="legacy"):
        load_pth(tmp_path / "legacy.pth")
    (tmp_path / "noise.pth").write_bytes(b"\x00" + np.random.default_rng(0).bytes(999))
    with pytest.raises(PthError, match="not a PyTorch checkpoint"):
        load_pth(tmp_path / "noise.pth")
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as zf:
        zf.writestr("readme.txt", "hi")
    with pytest.raises(PthError, match="data.pkl"):
        load_pth(tmp_path / "other.zip")
    with zipfile.ZipFile(tmp_path / "script.pt", "w") as zf:
        zf.writestr("archive/data.pkl", _op_checkpoint(pickle.NONE))
        zf.writestr("archive/constants.pkl", pickle.dumps(()))
    with pytest.raises(PthError, match="TorchScript"):
        load_pth(tmp_path / "script.pt")


def _member_data(path: Path, member: str) -> tuple[int, int]:
    """``(offset, size)`` of ``member``'s bytes in the zip ``path`` (after its local header)."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    with open(path, "rb") as f:
        f.seek(info.header_offset + 26)
        name_len, extra_len = struct.unpack("<HH", f.read(4))
    return info.header_offset + 30 + name_len + extra_len, info.file_size


def damaged_copy(dst: Path, member: str = "micro_spider_two/data/197") -> Path:
    """MICRO_PTH with 4 KiB zeroed in the middle of ``member``'s data (the zip directory still intact)."""
    raw = bytearray(MICRO_PTH.read_bytes())
    start, size = _member_data(MICRO_PTH, member)
    at = start + size // 2 - 2048
    assert any(raw[at : at + 4096])  # real weights there, so zeros change them
    raw[at : at + 4096] = bytes(4096)
    dst.write_bytes(bytes(raw))
    return dst


def test_damaged_member_is_refused_naming_it(tmp_path):
    """A .pth with 4 KiB overwritten inside a storage is refused, naming the member (zipfile.testzip)."""
    bad = damaged_copy(tmp_path / "bad.pth")
    with zipfile.ZipFile(bad) as zf:
        assert zf.testzip() == "micro_spider_two/data/197"
    with pytest.raises(PthError, match=r"bad.pth: member micro_spider_two/data/197 is damaged \(CRC-32 [0-9a-f]{8}, "):
        load_pth(bad)
    load_pth(bad, verify=False)  # the check is what refuses it: the structure is intact


def test_member_past_the_end_is_refused(tmp_path):
    """A member whose data the directory places past the end of the file (a torn copy, directory rewritten)."""
    raw = MICRO_PTH.read_bytes()
    # the member's central-directory entry: its name at +46, its sizes at +20 and +24; grow them past the end
    entry = raw.rfind(b"micro_spider_two/data/197") - 46
    assert raw[entry : entry + 4] == b"PK\x01\x02"
    big = struct.pack("<II", len(raw), len(raw))
    (tmp_path / "torn.pth").write_bytes(raw[: entry + 20] + big + raw[entry + 28 :])
    with pytest.raises(PthError, match=r"member micro_spider_two/data/197 is damaged \(.*past the end of the file"):
        load_pth(tmp_path / "torn.pth")


@pytest.mark.parametrize(
    "value, blobs, match",
    [
        (_op_tensor(6, 0, (6,), (1,), key="7"), {"0": BLOB}, "missing member archive/data/7"),
        (_op_tensor(6, 0, (6,), (1,)), {"0": BLOB[:8]}, "claims 6 x float32"),
        (_op_tensor(6, 2, (5,), (1,)), {"0": BLOB}, "overruns storage 0"),
        (_op_tensor(6, 0, (2, 3), (3,)), {"0": BLOB}, "overruns storage 0"),
    ],
    ids=["missing_member", "short_member", "size_overrun", "rank_mismatch"],
)
def test_bad_storage_records(tmp_path, value, blobs, match):
    with pytest.raises(PthError, match=match):
        load_pth(_write_zip(tmp_path / "bad.pth", _op_checkpoint(value), blobs))


def test_compressed_member_is_reported(tmp_path):
    with zipfile.ZipFile(tmp_path / "z.pth", "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("archive/data.pkl", _op_checkpoint(_op_tensor(6, 0, (6,), (1,))))
        zf.writestr("archive/data/0", BLOB)
    with pytest.raises(PthError, match="compressed"):
        load_pth(tmp_path / "z.pth")


# ------------------------------------------------------------------------------ against real torch


def _from_torch(t) -> np.ndarray:
    import torch

    if t.dtype == torch.bfloat16:  # numpy has no bf16: compare bit patterns
        return t.detach().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return t.detach().numpy()


def test_torch_agrees_both_ways(tmp_path):
    torch = pytest.importorskip("torch")
    src = _sample_checkpoint()
    save_pth(tmp_path / "ours.pth", src)
    with torch.serialization.safe_globals([argparse.Namespace]):
        theirs = torch.load(tmp_path / "ours.pth")
    assert theirs["args"] == src["args"]
    for key, value in src["model"].items():
        _assert_same(_from_torch(theirs["model"][key]), value)

    w = torch.randn(3, 4)
    sd = OrderedDict(
        w=w,
        w_t=w.t(),
        bf16=torch.randn(5, dtype=torch.bfloat16),
        p=torch.nn.Parameter(torch.ones(2)),
        n=torch.tensor(0),
    )
    torch.save({"model": sd, "args": argparse.Namespace(model="SPIDER_two()")}, tmp_path / "torch.pth")
    ours = load_pth(tmp_path / "torch.pth")
    for key, t in sd.items():
        _assert_same(ours["model"][key], _from_torch(t))
    assert np.shares_memory(ours["model"]["w"], ours["model"]["w_t"])
