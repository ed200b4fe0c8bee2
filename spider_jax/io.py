"""Files: safe readers of the files people give us and atomic writers of the files we leave behind.

**Readers.** A pickle is a program: ``pickle.load`` / ``np.load(..., allow_pickle=True)`` runs whatever
callable the file names (``os.system`` included). Nothing here calls them. :class:`AllowListUnpickler`
is the one allow-list unpickler of the package: it resolves only the globals of its allow-list
(:data:`NUMPY_GLOBALS` here: numpy's array / scalar reconstructors under numpy 1.x and 2.x names,
``numpy.dtype``, ``numpy.ndarray``, protocol-2 bytes, inert builtins; plain containers need no global),
refuses any other one before anything is imported, and honours ``BUILD`` (``__setstate__``) only on
instances of its ``buildable`` types. ``spider_jax.convert.pth`` subclasses it for torch checkpoints.

Benchmark and index files hide two container forms behind the ``.npz`` extension, and
:func:`load_arrays` reads both:

* a **zip archive** of ``.npy`` members (``np.savez``): LoFTR's ScanNet-1500 ``test.npz`` /
  ``intrinsics.npz``, the Aerial-MegaDepth index and per-image cameras, dust3r's preprocessed
  MegaDepth ``all_metadata.npz``; object members go through the allow-list unpickler, plain members are
  read with ``allow_pickle=False``;
* a bare **pickle of a dict** (``pickle.dump`` into a file named ``.npz``): LoFTR's
  ``megadepth_test_1500_scene_info/*.npz``. ``np.load(path, allow_pickle=True)`` returns the dict
  itself there, which is why ``with np.load(...) as f`` fails on the real files. Those were written
  by numpy 1.x, so their object arrays name ``numpy.core.multiarray._reconstruct``.

:func:`save_pickled_dict` writes the pickled-dict form, optionally with numpy 1.x module names (for
test layouts that look like the real files).

COLMAP's dense **array** files (``dense/stereo/depth_maps/*.{geometric,photometric}.bin``, normal maps):
:func:`read_colmap_array` / :func:`write_colmap_array` follow COLMAP's ``scripts/python/read_write_dense.py``
(``read_array`` / ``write_array``): a text header ``width&height&channels&`` then little-endian float32,
column-major over ``(width, height, channels)`` -- for a depth map, row after row of ``[H, W]``.

**Writers** never leave a half-written file under the final name: they write a temporary file in the
same folder, flush it to disk, then ``os.replace`` it (atomic on POSIX), so a run killed mid-write leaves
the previous version or nothing.

**Output folders** follow one rule, "refuse, or replace only what we wrote" (:func:`check_output_dir`,
:func:`replace_own_dir`): a command whose output is a folder refuses an existing path unless ``--overwrite``,
and even then replaces only a folder that holds its own marker file (an export's ``manifest.json``, a
checkpoint's ``metadata.json``, ...); a regular file, a symlink or any other folder is never deleted. The new
folder is written beside the old one and swapped in once complete (:func:`staged_dir`), so the old one
stays until then.
"""

from __future__ import annotations

import ast
import builtins
import contextlib
import io
import json
import os
import pickle
import shutil
import struct
import zipfile
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "NUMPY_GLOBALS",
    "AllowListUnpickler",
    "FileFormatError",
    "UnsafePickleError",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "read_colmap_array",
    "write_colmap_array",
    "load_arrays",
    "OutputExistsError",
    "check_output_dir",
    "replace_dir",
    "replace_own_dir",
    "staged_dir",
    "safe_unpickle",
    "save_pickled_dict",
]

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"


# ------------------------------------------------------------------------------------ safe readers


class FileFormatError(ValueError):
    """A file that is neither a zip ``.npz`` nor a pickled dict of arrays, or a corrupt one."""


class UnsafePickleError(FileFormatError):
    """A pickle that names a global outside the allow-list (it would run code); nothing was run."""


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for bytes; other codecs (zlib, ...) are refused."""
    if encoding.lower().replace("-", "").replace("_", "") not in ("latin1", "utf8"):
        raise ValueError(f"_codecs.encode with codec {encoding!r} is not allowed")
    return text.encode(encoding)


# numpy's own reduce callables, taken from numpy so the names match whatever numpy wrote the file.
_NP_RECONSTRUCT = np.empty(0).__reduce__()[0]
_NP_SCALAR = np.float64(0).__reduce__()[0]

NUMPY_GLOBALS: Mapping[tuple[str, str], Any] = {
    ("_codecs", "encode"): _latin1_encode,
    ("numpy", "dtype"): np.dtype,
    ("numpy", "ndarray"): np.ndarray,
    **{(m, "scalar"): _NP_SCALAR for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "_reconstruct"): _NP_RECONSTRUCT for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{("builtins", n): getattr(builtins, n) for n in ("set", "frozenset", "slice", "complex")},
}
"""What a pickle of plain numpy values names: arrays (object arrays included), dtypes, scalars, under
numpy 1.x (``numpy.core``) and 2.x (``numpy._core``) module names; protocol-2 bytes; inert builtins."""


class AllowListUnpickler(pickle._Unpickler):
    """Unpickles a stream that names only the globals of ``allowed``; anything else is refused unrun.

    The pure-Python unpickler, so ``BUILD`` can be vetted: it is honoured only on instances of
    ``buildable``. Persistent ids are refused. Every failure is one exception of the reader's own kind:
    the refusals come from :meth:`refuse_global` / :meth:`refuse_build` / :meth:`persistent_load`, a
    corrupt stream from :meth:`corrupt`; a subclass words them for its files (``own_errors`` are the
    exception types it passes through unchanged) and may add globals per instance in ``self.globals``.
    """

    dispatch = pickle._Unpickler.dispatch.copy()
    allowed: Mapping[tuple[str, str], Any] = NUMPY_GLOBALS
    buildable: tuple[type, ...] = (np.ndarray, np.dtype)
    own_errors: tuple[type[Exception], ...] = (FileFormatError,)

    def __init__(self, file, name: str, **kwargs):
        super().__init__(file, **kwargs)
        self.name = name
        self.globals = dict(self.allowed)

    def refuse_global(self, module: str, name: str) -> Exception:
        return UnsafePickleError(
            f"{self.name}: refusing to unpickle: it names the global '{module} {name}' ({module}.{name}), "
            "which is not on the allow-list (numpy arrays, dtypes and scalars, builtin containers). "
            "A data file must not run code; nothing from it was executed."
        )

    def refuse_build(self, target: Any) -> Exception:
        return UnsafePickleError(f"{self.name}: refusing to set state on {type(target).__name__}")

    def corrupt(self, e: Exception) -> Exception:
        return FileFormatError(f"{self.name}: corrupt or unsupported pickle ({type(e).__name__}: {e})")

    def load(self) -> Any:
        try:
            return super().load()
        except self.own_errors:
            raise
        except Exception as e:  # a corrupt or truncated stream: one clear error
            raise self.corrupt(e) from e

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self.globals[(module, name)]
        except KeyError:
            raise self.refuse_global(module, name) from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self.name}: refusing to unpickle: persistent id {pid!r}")

    def _load_build(self) -> None:
        target = self.stack[-2]
        if not isinstance(target, self.buildable):
            raise self.refuse_build(target)
        pickle._Unpickler.load_build(self)

    dispatch[pickle.BUILD[0]] = _load_build


def safe_unpickle(data: bytes, name: str) -> Any:
    """Unpickle ``data`` (named ``name`` in errors) with the allow-list; any failure is a :class:`FileFormatError`."""
    # latin1: numpy's advice for pickles from Python 2 (their str holds the array bytes).
    return AllowListUnpickler(io.BytesIO(data), name, encoding="latin1").load()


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
    atomic_write_bytes(path, buf.getvalue())
    return os.fspath(path)


def read_colmap_array(path) -> np.ndarray:
    """A COLMAP dense array file as float32 ``[H, W]`` (one channel) or ``[H, W, C]``; :class:`FileFormatError`
    when the header or the size is wrong."""
    with open(path, "rb") as f:
        data = f.read()
    fields, pos = [], 0
    for _ in range(3):
        end = data.find(b"&", pos, pos + 21)
        if end < 0 or not data[pos:end].strip().isdigit():
            raise FileFormatError(f"{path}: not a COLMAP array file (header 'width&height&channels&')")
        fields.append(int(data[pos:end]))
        pos = end + 1
    width, height, channels = fields
    body = data[pos:]
    if min(fields) < 1 or len(body) != 4 * width * height * channels:
        raise FileFormatError(
            f"{path}: COLMAP array header says {width}x{height}x{channels} float32, the file holds {len(body)} bytes"
        )
    array = np.frombuffer(body, "<f4").reshape((width, height, channels), order="F")
    array = np.transpose(array, (1, 0, 2)).astype(np.float32)
    return array[..., 0] if channels == 1 else array


def write_colmap_array(path, array) -> None:
    """Write ``[H, W]`` or ``[H, W, C]`` as a COLMAP dense array file (COLMAP's ``write_array``), atomically."""
    array = np.asarray(array, np.float32)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3:
        raise ValueError(f"a COLMAP array is [H, W] or [H, W, C], got shape {array.shape}")
    height, width, channels = array.shape
    body = np.transpose(array, (1, 0, 2)).reshape(-1, order="F").astype("<f4").tobytes()
    atomic_write_bytes(path, f"{width}&{height}&{channels}&".encode() + body)


# ----------------------------------------------------------------------------------------- writers


@contextlib.contextmanager
def atomic_writer(path):
    """``with atomic_writer(path) as f:`` a binary file that becomes ``path`` only once the block completes
    (temporary ``<path>.tmp<pid>``, fsync, ``os.replace``); an error or a kill leaves ``path`` as it was."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_writer`)."""
    with atomic_writer(path) as f:
        f.write(data)


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path, obj: Any, *, default=float) -> None:
    """``obj`` as indented JSON (``default`` converts what JSON lacks, numpy scalars by default)."""
    atomic_write_text(path, json.dumps(obj, indent=1, default=default) + "\n")


def replace_dir(tmp_dir, final_dir) -> None:
    """Move the finished ``tmp_dir`` to ``final_dir``, replacing what was there (never a mix of both): an old
    ``final_dir`` is moved aside first, put back if the move fails, and removed after."""
    old = None
    if os.path.exists(final_dir):
        old = f"{final_dir}.old{os.getpid()}"
        os.replace(final_dir, old)
    try:
        os.replace(tmp_dir, final_dir)  # fails (rather than merging) if a non-empty final_dir reappeared meanwhile
    except OSError:
        if old:
            os.replace(old, final_dir)
        raise
    if old:
        shutil.rmtree(old, ignore_errors=True)


class OutputExistsError(FileExistsError):
    """An output path that exists and may not be replaced (no ``--overwrite``, or not a folder we wrote)."""


def _owned(path: str, marker: str, fmt: str | None) -> bool:
    """``path`` is a real folder (not a symlink) holding the regular file ``marker`` (whose JSON ``format`` is
    ``fmt`` when given)."""
    file = os.path.join(path, marker)
    if os.path.islink(path) or not os.path.isdir(path) or os.path.islink(file) or not os.path.isfile(file):
        return False
    if fmt is None:
        return True
    try:
        with open(file, "rb") as f:
            obj = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(obj, dict) and obj.get("format") == fmt


def check_output_dir(path, *, overwrite: bool, marker: str, fmt: str | None = None, what: str = "output",
                     flag: str = "--overwrite", empty_ok: bool = False) -> None:  # fmt: skip
    """Refuse to write the output folder ``path`` where that would lose someone's data; call it before any
    work, and :func:`replace_own_dir` calls it again just before the swap.

    ``path`` may not exist; with ``empty_ok``, it may be an empty folder; with ``overwrite``, it may be a folder
    we wrote: one holding the file ``marker`` (with ``"format": fmt`` in its JSON when ``fmt`` is given).
    Anything else (a regular file, a symlink, a foreign folder, or any existing path without ``overwrite``)
    raises :class:`OutputExistsError` naming ``flag`` and what was found.
    """
    path = os.fspath(path)
    if not os.path.lexists(path):
        return
    is_dir = os.path.isdir(path) and not os.path.islink(path)
    if empty_ok and is_dir and not os.listdir(path):
        return
    own = _owned(path, marker, fmt)
    if own and overwrite:
        return
    if own:
        raise OutputExistsError(f"{path} already exists (an earlier {what}); pass {flag} to replace it")
    kind = "a symlink" if os.path.islink(path) else "a folder" if is_dir else "a file"
    label = f"{marker} with format {fmt!r}" if fmt else marker
    why = f"even with {flag}" if overwrite else f"and {flag} would not help"
    raise OutputExistsError(
        f"{path} already exists and is {kind} this tool did not write (no {label} in it); refusing to replace it "
        f"{why} ({flag} replaces only a folder this tool wrote): choose another path, or move it away yourself"
    )


def replace_own_dir(tmp_dir, final_dir, *, overwrite: bool, marker: str, fmt: str | None = None, **kw) -> None:
    """:func:`replace_dir` after :func:`check_output_dir` (same arguments): the finished ``tmp_dir`` becomes
    ``final_dir``; an old ``final_dir`` is replaced only when the rule allows it, and only once ``tmp_dir`` is
    complete."""
    check_output_dir(final_dir, overwrite=overwrite, marker=marker, fmt=fmt, **kw)
    replace_dir(tmp_dir, final_dir)


@contextlib.contextmanager
def staged_dir(final_dir, **rule):
    """``with staged_dir(final_dir) as tmp:`` a new empty folder ``.<name>.tmp<pid>`` beside ``final_dir`` (a
    ``str``) to write the output into. When the block completes, ``tmp`` replaces ``final_dir``: through
    :func:`replace_own_dir` when ``rule`` (its ``overwrite``, ``marker``, ... ) is given, so only a folder we
    wrote is replaced, else through :func:`replace_dir`. When the block or the swap raises (interrupts
    included), ``tmp`` is removed and ``final_dir`` is left as it was."""
    final = os.path.abspath(os.fspath(final_dir))
    tmp = os.path.join(os.path.dirname(final), f".{os.path.basename(final)}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        yield tmp
        if rule:
            replace_own_dir(tmp, final, **rule)
        else:
            replace_dir(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # only left when something above failed
