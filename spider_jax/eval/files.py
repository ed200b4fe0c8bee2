"""Benchmark and index files as their owners distribute them, read without running code.

Two container forms hide behind the ``.npz`` extension:

* a **zip archive** of ``.npy`` members (``np.savez``): LoFTR's ScanNet-1500 ``test.npz`` /
  ``intrinsics.npz``, the Aerial-MegaDepth index and per-image cameras, dust3r's preprocessed
  MegaDepth ``all_metadata.npz``;
* a bare **pickle of a dict** (``pickle.dump`` into a file named ``.npz``): LoFTR's
  ``megadepth_test_1500_scene_info/*.npz``. ``np.load(path, allow_pickle=True)`` returns the dict
  itself there, which is why ``with np.load(...) as f`` failed on the real files. Those were written
  by numpy 1.x, so their object arrays name ``numpy.core.multiarray._reconstruct``.

A pickle is a program: ``np.load(..., allow_pickle=True)`` runs whatever callable the file names
(``os.system`` included). :func:`load_arrays` never calls ``pickle.load``/``np.load`` with pickles on:
a pure-Python unpickler resolves only the globals of :data:`spider_jax.convert.pth.NUMPY_GLOBALS`
(numpy's array / scalar reconstructors under numpy 1.x and 2.x names, ``numpy.dtype``,
``numpy.ndarray``, protocol-2 bytes, inert builtins; plain containers need no global) and refuses any
other one with :class:`UnsafePickleError`, naming the file and the global, before anything is
imported. ``BUILD`` (``__setstate__``) is honoured only on arrays and dtypes. Object members of zip
archives go through the same unpickler; plain members are read with ``allow_pickle=False``.

:func:`save_pickled_dict` writes the pickled-dict form, optionally with numpy 1.x module names (for
test layouts that look like the real files).
"""

from __future__ import annotations

import ast
import io
import os
import pickle
import struct
import zipfile
from typing import Any

import numpy as np

from spider_jax.convert.pth import NUMPY_GLOBALS

__all__ = ["FileFormatError", "UnsafePickleError", "load_arrays", "safe_unpickle", "save_pickled_dict"]

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_BUILDABLE = (np.ndarray, np.dtype)


class FileFormatError(ValueError):
    """A file that is neither a zip ``.npz`` nor a pickled dict of arrays, or a corrupt one."""


class UnsafePickleError(FileFormatError):
    """A pickle that names a global outside the allow-list (it would run code); nothing was run."""


class _SafeUnpickler(pickle._Unpickler):
    """Allow-list unpickler (see the module docstring). The pure-Python class, so ``BUILD`` can be vetted."""

    dispatch = pickle._Unpickler.dispatch.copy()

    def __init__(self, file, name: str):
        # latin1: numpy's advice for pickles from Python 2 (their str holds the array bytes).
        super().__init__(file, encoding="latin1")
        self._name = name

    def find_class(self, module: str, name: str) -> Any:
        try:
            return NUMPY_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self._name}: refusing to unpickle: it names the global '{module} {name}' ({module}.{name}), "
                "which is not on the allow-list (numpy arrays, dtypes and scalars, builtin containers). "
                "A data file must not run code; nothing from it was executed."
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._name}: refusing to unpickle: persistent id {pid!r}")

    def _load_build(self) -> None:
        target = self.stack[-2]
        if not isinstance(target, _BUILDABLE):
            raise UnsafePickleError(f"{self._name}: refusing to set state on {type(target).__name__}")
        pickle._Unpickler.load_build(self)

    dispatch[pickle.BUILD[0]] = _load_build


def safe_unpickle(data: bytes, name: str) -> Any:
    """Unpickle ``data`` (named ``name`` in errors) with the allow-list; any failure is a :class:`FileFormatError`."""
    try:
        return _SafeUnpickler(io.BytesIO(data), name).load()
    except FileFormatError:
        raise
    except Exception as e:  # a corrupt or truncated stream: one clear error
        raise FileFormatError(f"{name}: corrupt or unsupported pickle ({type(e).__name__}: {e})") from e


def _read_npy(data: bytes, name: str) -> np.ndarray:
    """One ``.npy`` payload; object arrays through :func:`safe_unpickle`, others with ``allow_pickle=False``."""
    if not data.startswith(_NPY_MAGIC) or len(data) < 10:
        raise FileFormatError(f"{name}: not a .npy array")
    major = data[6]
    if major == 1:
        (size,), start = struct.unpack("<H", data[8:10]), 10
    elif major in (2, 3):
        (size,), start = struct.unpack("<I", data[8:12]), 12
    else:
        raise FileFormatError(f"{name}: unsupported .npy format version {major}")
    try:
        header = ast.literal_eval(data[start : start + size].decode("utf-8" if major == 3 else "latin1"))
        dtype = np.lib.format.descr_to_dtype(header["descr"])
    except (ValueError, SyntaxError, KeyError, TypeError) as e:
        raise FileFormatError(f"{name}: corrupt .npy header ({e})") from e
    if not dtype.hasobject:
        try:
            return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise FileFormatError(f"{name}: corrupt .npy data ({e})") from e
    array = safe_unpickle(data[start + size :], name)
    if not isinstance(array, np.ndarray):
        raise FileFormatError(f"{name}: object .npy does not hold an array ({type(array).__name__})")
    return array


def _read_zip(path: str) -> dict[str, np.ndarray]:
    try:
        with zipfile.ZipFile(path) as zf:
            members = [m for m in zf.namelist() if m.endswith(".npy")]
            return {m[: -len(".npy")]: _read_npy(zf.read(m), f"{path}[{m}]") for m in members}
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise FileFormatError(f"{path}: corrupt zip .npz ({e})") from e


def load_arrays(path) -> dict[str, Any]:
    """The key -> value mapping of an ``.npz`` in either form (module docstring), or of a pickled dict
    (also a 0-d object ``.npy`` holding one, RoMa's ``prep_scene_info`` style).

    Raises:
      UnsafePickleError: the file names a disallowed global (nothing was run).
      FileFormatError: any other unreadable content. OSError: the file cannot be opened.
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(_ZIP_MAGIC):
        return _read_zip(path)
    with open(path, "rb") as f:
        data = f.read()
    if head.startswith(_NPY_MAGIC):
        obj = _read_npy(data, path)
        if obj.dtype.hasobject and obj.shape == ():
            obj = obj.item()
        if not isinstance(obj, dict):
            return {"arr_0": obj}
    else:  # anything else is tried as a pickle (of any protocol): safe whatever it holds
        try:
            obj = safe_unpickle(data, path)
        except UnsafePickleError:
            raise
        except FileFormatError as e:
            raise FileFormatError(f"{e} (neither a zip .npz, a .npy nor a pickle; starts with {head!r})") from e
    if not isinstance(obj, dict):
        raise FileFormatError(f"{path}: the pickle holds a {type(obj).__name__}, not a dict of arrays")
    return obj


class _LegacyNumpyPickler(pickle._Pickler):
    """Writes ``numpy._core.*`` globals under numpy 1.x's ``numpy.core.*`` names (what old files contain)."""

    def save_global(self, obj, name=None):
        module = getattr(obj, "__module__", None) or ""
        if not module.startswith("numpy._core"):
            return super().save_global(obj, name)
        module = "numpy.core" + module[len("numpy._core") :]
        name = name or obj.__qualname__
        if self.proto >= 4:
            self.save(module)
            self.save(name)
            self.write(pickle.STACK_GLOBAL)
        else:
            self.write(pickle.GLOBAL + f"{module}\n{name}\n".encode("ascii"))
        self.memoize(obj)


def save_pickled_dict(path, obj: dict, legacy_numpy_names: bool = True, protocol: int = 4) -> str:
    """Write ``obj`` as a bare pickle (LoFTR's scene-info form); ``legacy_numpy_names`` names numpy's
    reconstructors as numpy 1.x did (``numpy.core.multiarray``). Deterministic for equal input."""
    buf = io.BytesIO()
    pickler = (_LegacyNumpyPickler if legacy_numpy_names else pickle._Pickler)(buf, protocol=protocol)
    pickler.dump(obj)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "wb") as f:
        f.write(buf.getvalue())
    return os.fspath(path)
