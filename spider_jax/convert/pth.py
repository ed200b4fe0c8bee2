"""Read and write PyTorch ``.pth`` checkpoints without torch.

A torch>=1.6 checkpoint is an uncompressed zip archive::

    <archive>/data.pkl        protocol-2 pickle of the saved object
    <archive>/data/<key>      one raw little-endian blob per storage
    <archive>/byteorder       "little"
    <archive>/version         "3"

Inside ``data.pkl`` every tensor is a reduce call
``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)`` whose
``storage`` is a persistent id ``('storage', torch.FloatStorage, key, location, numel)`` naming a blob;
offsets, sizes and strides count elements, not bytes.

Reading (:func:`load_pth`) maps the whole file once with ``mmap`` and turns each storage into a
read-only ``np.frombuffer`` view of its zip member, and each tensor into a strided ``np.ndarray``
over that storage. Nothing is copied, so loading a 2.8 GB checkpoint costs only the pickle; pages
are read when a converter touches an array. Tensors that share a torch storage share memory. Every
array's ``.base`` chain (tensor -> storage array -> memoryview -> ``mmap``) is the holder that keeps
the mapping open exactly as long as an array is alive; no explicit close is needed (nor possible
while arrays exist).

Before anything is unpickled, every member is checked against the zip directory (:func:`verify_members`):
its data must lie inside the file and its CRC-32 must match, so a damaged or truncated download is refused
naming the member (``data/197``) rather than converted into wrong weights. That reads every byte once, in
16 MiB chunks with ``zlib.crc32`` through ``readinto`` (page cache, no copy held, nothing mapped): about a
second per GB from a warm cache; a converter touches every byte anyway.

Only an allow-list of globals may be named by the pickle (read with a subclass of
:class:`spider_jax.io.AllowListUnpickler`: tensor rebuilders, storage dtype markers,
``OrderedDict``, ``argparse.Namespace``, ``torch.Size``, numpy scalars/arrays/dtypes and a few inert
builtins); anything else raises :class:`PthError` before it is imported. ``BUILD`` (``__setstate__``)
is only honoured on instances of the few types that need it, so a file cannot set attributes on an
allowed class or function either.

Writing (:func:`save_pth`) produces the same layout, readable by ``torch.load``. Both directions use
the pure-Python ``pickle._Pickler``/``pickle._Unpickler`` because only they let a subclass hook one
opcode: the writer emits ``GLOBAL torch._utils _rebuild_tensor_v2`` for a local placeholder without
importing (or faking) torch in ``sys.modules``, and the reader vets ``BUILD``. ``data.pkl`` holds no
tensor data, so the slower pure-Python pickle costs milliseconds.
"""

from __future__ import annotations

import argparse
import io
import math
import mmap
import operator
import pickle
import struct
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from spider_jax.io import NUMPY_GLOBALS, AllowListUnpickler

__all__ = ["LazyTensor", "PthError", "iter_tensors", "load_pth", "save_pth", "verify_members"]

_ALIGN = 64  # torch.save starts every record on a 64-byte boundary
_CHUNK = 64 << 20  # bytes per write call when streaming a blob
_ZIP_MAGIC = b"PK\x03\x04"
_LOCAL_HEADER = 30  # fixed part of a zip local file header
_CRC_CHUNK = 1 << 24  # bytes read at a time by verify_members
_PADDING_FIELD = 0x4246  # extra-field id b"FB" that torch uses for alignment padding

# torch storage class name -> element dtype; the same table drives reading and writing.
_STORAGE_DTYPES = {
    "FloatStorage": np.dtype(np.float32),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "DoubleStorage": np.dtype(np.float64),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
}
_STORAGE_FOR_DTYPE = {dtype: name for name, dtype in _STORAGE_DTYPES.items()}


class PthError(ValueError):
    """A file is not a loadable torch>=1.6 checkpoint, or it asks for something unsafe."""


@dataclass(frozen=True)
class _TorchGlobal:
    """Stand-in for a torch object that a pickle names by ``module.name``.

    The reader hands these out from ``find_class`` (storage dtype markers, ``torch.Tensor``); the
    writer pickles them as ``GLOBAL module name``. Frozen, so a pickle cannot alter a shared marker.
    """

    module: str
    name: str
    dtype: np.dtype | None = None

    def __call__(self, *args: Any) -> Any:
        # save_reduce() insists that a reduce function is callable; this one is only ever pickled.
        raise TypeError(f"{self.module}.{self.name} is a placeholder for torch, not callable")


_STORAGE_MARKERS = {name: _TorchGlobal("torch", name, dtype) for name, dtype in _STORAGE_DTYPES.items()}
_UNTYPED_STORAGE = _TorchGlobal("torch", "UntypedStorage", np.dtype(np.uint8))
_TENSOR_TYPE = _TorchGlobal("torch", "Tensor")
_REBUILD_TENSOR_V2 = _TorchGlobal("torch._utils", "_rebuild_tensor_v2")


# ----------------------------------------------------------------------------------------- reading


@dataclass(frozen=True, eq=False)
class _Storage:
    """A storage record from ``persistent_load``: its key and the flat read-only array over the blob."""

    key: str
    array: np.ndarray


# io.NUMPY_GLOBALS plus what a torch checkpoint names besides its tensor rebuilders.
_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): OrderedDict,
    ("argparse", "Namespace"): argparse.Namespace,
    ("torch", "Size"): tuple,
    ("torch", "Tensor"): _TENSOR_TYPE,
    ("torch", "UntypedStorage"): _UNTYPED_STORAGE,
    **NUMPY_GLOBALS,
    **{("torch", name): marker for name, marker in _STORAGE_MARKERS.items()},
}
# BUILD (__setstate__ / __dict__ update) is legitimate only on fresh instances of these.
_BUILDABLE = (argparse.Namespace, OrderedDict, np.ndarray, np.dtype)


def _extent(offset: int, size: tuple[int, ...], stride: tuple[int, ...]) -> int:
    """Number of storage elements a strided view needs, counted from the storage start."""
    if 0 in size:
        return 0
    return offset + 1 + sum((n - 1) * s for n, s in zip(size, stride))


def _data_offset(mm: mmap.mmap, info: zipfile.ZipInfo) -> int:
    """Absolute file offset of a member's data: its local header is followed by name and extra field,
    whose lengths (unlike the central directory's) include torch's alignment padding."""
    header = mm[info.header_offset : info.header_offset + _LOCAL_HEADER]
    if len(header) < _LOCAL_HEADER or header[:4] != _ZIP_MAGIC:
        raise PthError(f"member {info.filename} has no local zip header (corrupt file)")
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + _LOCAL_HEADER + name_len + extra_len


class _Unpickler(AllowListUnpickler):
    """:class:`spider_jax.io.AllowListUnpickler` for one checkpoint, plus what torch needs: storages as
    persistent ids (mapped lazily, cached by key), the tensor rebuilders, torch's allowed globals and
    :class:`PthError` for every refusal.

    The tensor rebuilders are bound methods (they need the file name for errors); bound methods
    accept no attributes, and ``BUILD`` is refused on them anyway.
    """

    allowed = _SAFE_GLOBALS
    buildable = _BUILDABLE
    own_errors = (PthError,)

    def __init__(self, file: Any, zf: zipfile.ZipFile, mm: mmap.mmap, prefix: str, name: str):
        super().__init__(file, name)
        self._zf, self._mm, self._prefix = zf, mm, prefix
        self._storages: dict[str, _Storage] = {}
        self.globals |= {
            ("torch._utils", "_rebuild_tensor_v2"): self._rebuild_tensor_v2,
            ("torch._utils", "_rebuild_parameter"): self._rebuild_parameter,
            ("torch._tensor", "_rebuild_from_type_v2"): self._rebuild_from_type_v2,
        }

    def refuse_global(self, module: str, name: str) -> Exception:
        return PthError(
            f"blocked global {module}.{name} in {self.name}: this file wants to execute code "
            "outside the allow-list (tensors, dicts, Namespace, numpy values); refusing"
        )

    def refuse_build(self, target: Any) -> Exception:
        return PthError(f"{self.name}: refusing to set state on {type(target).__name__} {target!r}")

    def corrupt(self, e: Exception) -> Exception:  # any failure inside a corrupt pickle becomes one clear error
        return PthError(f"{self.name}: corrupt or unsupported data.pkl ({type(e).__name__}: {e})")

    def persistent_load(self, pid: Any) -> _Storage:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise PthError(f"{self.name}: unsupported persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid  # location ('cpu', 'cuda:0') is irrelevant here
        if not isinstance(storage_type, _TorchGlobal) or storage_type.dtype is None:
            raise PthError(f"{self.name}: storage {key!r} has no storage type ({storage_type!r})")
        storage = self._storages.get(key)
        if storage is None:
            storage = self._storages[key] = self._map_storage(str(key), storage_type.dtype, numel)
        elif storage.array.dtype != storage_type.dtype:
            raise PthError(
                f"{self.name}: storage {key!r} is read as both {storage.array.dtype} and {storage_type.dtype}"
            )
        return storage

    def _map_storage(self, key: str, dtype: np.dtype, numel: int) -> _Storage:
        member = f"{self._prefix}data/{key}"
        try:
            info = self._zf.getinfo(member)
        except KeyError:
            raise PthError(f"{self.name}: storage record points at missing member {member}") from None
        if info.compress_type != zipfile.ZIP_STORED:
            raise PthError(
                f"{self.name}: member {member} is compressed (zip method {info.compress_type}); "
                "torch stores storages uncompressed, so re-save it with torch.save or `zip -0`"
            )
        numel = operator.index(numel)
        if not 0 <= numel * dtype.itemsize <= info.file_size:
            raise PthError(
                f"{self.name}: storage {key} claims {numel} x {dtype} but member {member} has {info.file_size} bytes"
            )
        start = _data_offset(self._mm, info)
        if start + info.file_size > len(self._mm):
            raise PthError(f"{self.name}: member {member} runs past the end of the file (truncated)")
        return _Storage(key, np.frombuffer(self._mm, dtype, count=numel, offset=start))

    def _rebuild_tensor_v2(
        self,
        storage: Any,
        storage_offset: Any,
        size: Any,
        stride: Any,
        requires_grad: Any = False,
        backward_hooks: Any = None,
        metadata: Any = None,
    ) -> np.ndarray:
        """A strided read-only view of the storage; autograd flags, hooks and metadata are dropped."""
        if not isinstance(storage, _Storage):
            raise PthError(f"{self.name}: _rebuild_tensor_v2 got a {type(storage).__name__}, not a storage")
        offset = operator.index(storage_offset)
        size, stride = tuple(map(operator.index, size)), tuple(map(operator.index, stride))
        flat = storage.array
        valid = len(size) == len(stride) and min((offset, *size, *stride)) >= 0
        if not valid or _extent(offset, size, stride) > flat.size:
            raise PthError(
                f"{self.name}: tensor of size {size}, stride {stride} at offset {offset} "
                f"overruns storage {storage.key} ({flat.size} elements)"
            )
        # np.ndarray(buffer=...) rather than as_strided: `.base` stays the storage array, which keeps
        # the mmap alive and lets save_pth recover the sharing when a loaded dict is written back.
        item = flat.itemsize
        strides = [s * item for s in stride]
        return np.ndarray(size, flat.dtype, buffer=flat, offset=offset * item, strides=strides)

    def _rebuild_parameter(self, data: Any, requires_grad: Any = False, backward_hooks: Any = None) -> Any:
        """``nn.Parameter`` is just its tensor here."""
        return data

    def _rebuild_from_type_v2(self, func: Any, new_type: Any, args: Any, state: Any) -> Any:
        """A plain tensor carrying python attributes (``state``, dropped); tensor subclasses are refused."""
        if new_type is not _TENSOR_TYPE:
            raise PthError(f"{self.name}: tensor subclass {new_type!r} is not supported")
        return func(*args)


def _archive_prefix(zf: zipfile.ZipFile, name: str) -> str:
    """The ``<archive>/`` directory that holds ``data.pkl`` (torch names it after the file stem)."""
    names = zf.namelist()
    if any(n.endswith("/constants.pkl") for n in names):  # its data.pkl would only name __torch__ classes
        raise PthError(
            f"{name}: a TorchScript archive (torch.jit.save); load it in torch and torch.save its state_dict()"
        )
    found = [n[: -len("data.pkl")] for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
    if len(found) != 1:
        raise PthError(
            f"{name}: expected exactly one <archive>/data.pkl, found {len(found)}; not a torch.save checkpoint"
        )
    return found[0]


def _check_header(head: bytes, path: Path) -> None:
    """Explain files that are not zip checkpoints before zipfile gives a vaguer error."""
    if head.startswith(b"PK"):
        return
    if head[:1] == pickle.PROTO:
        raise PthError(
            f"{path}: legacy (pre-1.6, non-zip) torch serialization is not supported; "
            "re-save it with torch.save(obj, path) in torch>=1.6"
        )
    raise PthError(f"{path}: not a PyTorch checkpoint (no zip signature; starts with {head[:8]!r})")


def _damaged(path: Path, member: str, why: str) -> PthError:
    return PthError(
        f"{path}: member {member} is damaged ({why}); the file is corrupt or incomplete, so nothing was read "
        "from it: re-download or re-save it"
    )


def _stored_crc(f: Any, start: int, size: int, buf: memoryview) -> int | None:
    """CRC-32 of ``size`` bytes of ``f`` from ``start``; None when the file ends first."""
    f.seek(start)
    crc = 0
    while size:
        n = f.readinto(buf[: min(size, len(buf))])
        if not n:
            return None
        crc = zlib.crc32(buf[:n], crc)
        size -= n
    return crc


def verify_members(f: Any, zf: zipfile.ZipFile, mm: mmap.mmap, path: Path) -> None:
    """Check every member of the open checkpoint ``f`` (``zf`` over it, ``mm`` its mapping) against the zip
    directory: sizes, data inside the file, CRC-32; raises :class:`PthError` naming the first damaged member."""
    infos = zf.infolist()
    buf = memoryview(bytearray(min(_CRC_CHUNK, max((i.file_size for i in infos), default=0))))
    for info in infos:
        if info.compress_type != zipfile.ZIP_STORED:  # zipfile inflates it and checks the CRC at its end
            try:
                with zf.open(info) as member:
                    while member.read(_CRC_CHUNK):
                        pass
            except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
                raise _damaged(path, info.filename, str(e)) from None
            continue
        if info.compress_size != info.file_size:
            raise _damaged(path, info.filename, f"stored, yet {info.compress_size} bytes for {info.file_size}")
        try:
            start = _data_offset(mm, info)
        except PthError:
            raise _damaged(path, info.filename, "no local zip header at its offset") from None
        if start + info.file_size > len(mm):
            raise _damaged(path, info.filename, f"its {info.file_size} bytes run past the end of the file (truncated)")
        crc = _stored_crc(f, start, info.file_size, buf)
        if crc != info.CRC:
            got = "the file ends first" if crc is None else f"{crc:08x}"
            raise _damaged(path, info.filename, f"CRC-32 {got}, the zip directory says {info.CRC:08x}")


def load_pth(path: str | Path, *, verify: bool = True) -> Any:
    """Load a torch>=1.6 ``.pth`` without torch; tensors become lazy read-only numpy views.

    Returns the unpickled top-level object: for SPIDER/MASt3R releases a dict with ``'model'`` (the
    state_dict) and ``'args'`` (an ``argparse.Namespace``); for torchvision a bare ``OrderedDict``.
    bfloat16 tensors come back as ``ml_dtypes.bfloat16`` arrays; ``nn.Parameter`` as plain arrays.
    Raises :class:`PthError` for legacy/corrupt/non-checkpoint files and for disallowed globals; with
    ``verify`` (the default) every member's CRC-32 and extent are checked first (:func:`verify_members`).
    """
    path = Path(path)
    with open(path, "rb") as f:
        _check_header(f.read(8), path)
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)  # dups the fd: outlives `f`
        try:
            zf = zipfile.ZipFile(f)
        except zipfile.BadZipFile as e:
            raise PthError(f"{path}: truncated or corrupt zip ({e}); re-download or re-save it") from None
        with zf:
            prefix = _archive_prefix(zf, path.name)
            if verify:
                verify_members(f, zf, mm, path)
            if prefix + "byteorder" in zf.namelist() and zf.read(prefix + "byteorder") != b"little":
                raise PthError(f"{path}: big-endian checkpoints are not supported")
            with zf.open(prefix + "data.pkl") as pkl:
                return _Unpickler(pkl, zf, mm, prefix, path.name).load()


def iter_tensors(obj: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, np.ndarray]]:
    """Yield ``(prefix + dotted key, array)`` for every array in nested mappings, in insertion order.

    Lets a converter stream a checkpoint one tensor at a time: ``iter_tensors(ckpt['model'])`` yields
    the state_dict keys; ``iter_tensors(ckpt)`` yields ``'model.<key>'``. Non-array leaves are skipped.
    """
    for key, value in obj.items():
        name = f"{prefix}{key}"
        if isinstance(value, np.ndarray):
            yield name, value
        elif isinstance(value, Mapping):
            yield from iter_tensors(value, name + ".")


# ----------------------------------------------------------------------------------------- writing


@dataclass(frozen=True, eq=False)
class LazyTensor:
    """A tensor that :func:`save_pth` materialises only while writing its blob.

    ``shape`` and ``dtype`` go into ``data.pkl`` up front; ``fn()`` must return an array of exactly
    that shape (it is cast to ``dtype``) and is called once, so only one such array lives at a time.
    """

    shape: tuple[int, ...]
    dtype: Any
    fn: Callable[[], np.ndarray]

    def materialize(self) -> np.ndarray:
        arr = np.asarray(self.fn(), dtype=self.dtype)
        if arr.shape != tuple(self.shape):
            raise ValueError(f"LazyTensor fn returned shape {arr.shape}, declared {tuple(self.shape)}")
        return arr


@dataclass(frozen=True, eq=False)
class _StorageRef:
    """One storage to write: ``source`` is a contiguous root array, a standalone array or a LazyTensor."""

    key: str
    dtype: np.dtype
    numel: int
    source: np.ndarray | LazyTensor

    def blob(self) -> np.ndarray:
        """The storage as contiguous little-endian bytes; copies only standalone/lazy/big-endian data."""
        src = self.source.materialize() if isinstance(self.source, LazyTensor) else self.source
        flat = np.ascontiguousarray(src, dtype=self.dtype.newbyteorder("<")).reshape(-1)
        if flat.size != self.numel:
            raise ValueError(f"storage {self.key}: got {flat.size} elements, expected {self.numel}")
        return flat.view(np.uint8)


def _contiguous_strides(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Row-major strides in elements, as torch computes them."""
    return tuple(math.prod(shape[i + 1 :]) for i in range(len(shape)))


def _as_view(a: np.ndarray) -> tuple[np.ndarray, int, tuple[int, ...]]:
    """Express ``a`` as ``(root, offset, strides)`` over the contiguous array that owns its memory, so
    views and tied weights share one storage as in torch. Falls back to ``(a, 0, contiguous)`` (a copy
    at write time) when torch cannot express it: negative strides, dtype views, big-endian data."""
    root = a
    while isinstance(root.base, np.ndarray):
        root = root.base
    item = a.itemsize
    start = a.__array_interface__["data"][0] - root.__array_interface__["data"][0]
    strides = tuple(s // item for s in a.strides)
    expressible = (
        root.dtype == a.dtype == a.dtype.newbyteorder("<")
        and root.flags.c_contiguous
        and a.size > 0
        and start >= 0
        and start % item == 0
        and all(s >= 0 and s % item == 0 for s in a.strides)
    )
    if expressible and _extent(start // item, a.shape, strides) <= root.size:
        return root, start // item, strides
    return a, 0, _contiguous_strides(a.shape)


def _save_torch_global(pickler: pickle._Pickler, obj: _TorchGlobal) -> None:
    """Write ``obj`` as a protocol-2 ``GLOBAL`` opcode, exactly as save_global would for a real torch."""
    pickler.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())
    pickler.memoize(obj)


class _Pickler(pickle._Pickler):
    """Pickles arrays/LazyTensors as torch tensors and collects their storages in key order."""

    dispatch = pickle._Pickler.dispatch.copy()
    dispatch[_TorchGlobal] = _save_torch_global

    def __init__(self, file: io.BytesIO):
        super().__init__(file, protocol=2)
        self.storages: dict[int, _StorageRef] = {}  # id(source) -> ref; sources stay alive in `obj`

    def persistent_id(self, obj: Any) -> tuple | None:
        if isinstance(obj, _StorageRef):
            marker = _STORAGE_MARKERS[_STORAGE_FOR_DTYPE[obj.dtype]]
            return ("storage", marker, obj.key, "cpu", obj.numel)
        return None

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, LazyTensor):
            size = tuple(map(int, obj.shape))
            source, offset, stride = obj, 0, _contiguous_strides(size)
            dtype, numel = np.dtype(obj.dtype), math.prod(size)
        elif isinstance(obj, np.ndarray):
            size = tuple(map(int, obj.shape))
            source, offset, stride = _as_view(obj)
            dtype, numel = obj.dtype.newbyteorder("="), source.size
        else:
            return NotImplemented
        if dtype not in _STORAGE_FOR_DTYPE:
            raise TypeError(
                f"save_pth cannot store dtype {dtype} (supported: {', '.join(str(d) for d in _STORAGE_FOR_DTYPE)})"
            )
        ref = self.storages.get(id(source))
        if ref is None:
            ref = self.storages[id(source)] = _StorageRef(str(len(self.storages)), dtype, numel, source)
        args = (ref, int(offset), size, tuple(map(int, stride)), False, OrderedDict())
        return _REBUILD_TENSOR_V2, args


def _write_member(f: Any, zf: zipfile.ZipFile, name: str, data: Any) -> None:
    """Append one ZIP_STORED member whose data starts on a 64-byte boundary, as torch.save does, so
    readers may mmap storages aligned; ``data`` (bytes-like) is written in chunks, never copied."""
    view = memoryview(data).cast("B")
    zip64 = view.nbytes > zipfile.ZIP64_LIMIT
    # Local header = 30 bytes + name + extra; zipfile appends a 20-byte zip64 field when forced.
    header_end = f.tell() + _LOCAL_HEADER + len(name.encode()) + (20 if zip64 else 0) + 4
    pad = -header_end % _ALIGN
    info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
    info.extra = struct.pack("<HH", _PADDING_FIELD, pad) + b"Z" * pad
    with zf.open(info, "w", force_zip64=zip64) as dest:
        for start in range(0, view.nbytes, _CHUNK):
            dest.write(view[start : start + _CHUNK])


def save_pth(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as a torch>=1.6 zip checkpoint that ``torch.load`` accepts, without torch.

    Every ``np.ndarray`` (including 0-d) and :class:`LazyTensor` in ``obj`` becomes a CPU tensor
    (float32/16/64, bfloat16, int8/16/32/64, uint8, bool); other values (dicts, ``OrderedDict``,
    ``argparse.Namespace``, numbers, strings, lists) are pickled as usual. The same array object
    used twice becomes one tied tensor; views of a common contiguous array share its storage.

    Streams: ``data.pkl`` is pickled first (it holds no data), then each storage is materialised and
    written one at a time, so at most one tensor copy (a lazy or non-contiguous one) exists at once.
    Loading a ``Namespace`` in torch needs ``weights_only=False`` or ``torch.serialization.safe_globals``.
    """
    buf = io.BytesIO()
    pickler = _Pickler(buf)
    pickler.dump(obj)
    with open(path, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as zf:
        _write_member(f, zf, "archive/data.pkl", buf.getbuffer())
        _write_member(f, zf, "archive/byteorder", b"little")
        for ref in pickler.storages.values():
            _write_member(f, zf, f"archive/data/{ref.key}", ref.blob())
        _write_member(f, zf, "archive/version", b"3\n")
