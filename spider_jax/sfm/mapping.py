"""Mapping through pycolmap 4.2.1: ``incremental_mapping`` (COLMAP's mapper, with its local and global
bundle adjustments) or ``global_mapping`` (GLOMAP: rotation averaging, global positioning, bundle
adjustment), the largest model kept and written atomically as ``sparse/0`` in binary and text.
"""

from __future__ import annotations

import contextlib
import difflib
import os
import pathlib
import shutil
from collections.abc import Sequence

from spider_jax.io import staged_dir
from spider_jax.sfm import CalibrationError
from spider_jax.sfm.database import require_pycolmap

MAPPERS = ("incremental", "global")


@contextlib.contextmanager
def colmap_logging(quiet: bool):
    """While active, with ``quiet``: COLMAP's (glog) messages below errors are dropped (``minloglevel``:
    ERROR), so the mapper's and the verification's INFO and WARNING lines leave stderr; errors still print.
    The level is restored on exit. Without pycolmap, or without ``quiet``, nothing changes."""
    try:
        import pycolmap
    except ImportError:
        pycolmap = None
    if not quiet or pycolmap is None:
        yield
        return
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.ERROR.value)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def mapper_options(mapper: str, n_images: int, seed: int = 0, settings: Sequence[str] = (), fixed_intrinsics=False):
    """pycolmap's options of ``mapper`` (``IncrementalPipelineOptions`` / ``GlobalPipelineOptions``): COLMAP's
    defaults and ours (a fixed principal point for the incremental mapper's bundle adjustment, ``min_model_size``
    at most half the images, ``random_seed``; with ``fixed_intrinsics``, known intrinsics, no refinement of
    focal length, principal point or extra parameters by either mapper's bundle adjustment:
    :func:`spider_jax.sfm.intrinsics.hold_fixed`), then ``settings``, ``NAME=VALUE`` strings that COLMAP's
    command line would take as ``--Mapper.NAME``.

    ``NAME`` is an attribute of the pipeline options or of one of its nested option groups (``mapper``,
    ``triangulation``, ...), found in that order; a dotted ``group.NAME`` picks the group. ``VALUE`` is parsed
    as the option's type: bool (true/false/1/0), int, float, string or path. Settings win over ours
    (``min_model_size``, ``random_seed``, ``ba_refine_focal_length`` of known intrinsics, ...).

    Raises:
      CalibrationError: an unknown mapper or option name (with the closest names), a plain name in several
        groups, an option that is not a number, bool, string or path, or a value that is not of its type.
    """
    pycolmap = require_pycolmap()
    if mapper not in MAPPERS:
        raise CalibrationError(f"--mapper {mapper!r}: use one of {MAPPERS}")
    if mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.ba_refine_principal_point = False
    else:
        options = pycolmap.GlobalPipelineOptions()
    options.min_model_size = min(options.min_model_size, max(2, n_images // 2))
    options.random_seed = seed
    if fixed_intrinsics:
        from spider_jax.sfm.intrinsics import hold_fixed

        hold_fixed(options)
    for setting in settings:
        _set_option(options, mapper, setting)
    return options


_SCALARS = (bool, int, float, str, os.PathLike)  # what a command-line string can set


def _fields(obj) -> dict:
    """The public data attributes of a pybind options object."""
    values = {name: getattr(obj, name) for name in dir(obj) if not name.startswith("_")}
    return {name: v for name, v in values.items() if not callable(v)}


def _is_group(value) -> bool:
    """A nested options object (not a scalar, a path, an enum, a list or a set)."""
    return not isinstance(value, (*_SCALARS, list, set, tuple)) and not hasattr(type(value), "__members__")


def _set_option(options, mapper: str, setting: str) -> None:
    name, sep, text = setting.partition("=")
    name, text = name.strip(), text.strip()
    where = f"--mapper-option {setting!r} ({mapper} mapper)"
    if not sep or not name:
        raise CalibrationError(f"{where}: expected NAME=VALUE, e.g. init_min_tri_angle=8")
    *path, leaf = name.split(".")
    target = options
    for group in path:
        if not hasattr(target, group) or not _is_group(getattr(target, group)):
            raise CalibrationError(f"{where}: {group!r} is not an option group")
        target = getattr(target, group)
    if not path and not hasattr(options, leaf):  # a nested group's option, by its plain name
        groups = {g: v for g, v in _fields(options).items() if _is_group(v) and hasattr(v, leaf)}
        if len(groups) > 1:
            raise CalibrationError(f"{where}: {leaf!r} is in {len(groups)} groups: say which, "
                                   + " or ".join(f"{g}.{leaf}" for g in groups))  # fmt: skip
        target = next(iter(groups.values()), target)
    if not hasattr(target, leaf):
        known = _option_names(options)
        close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise CalibrationError(f"{where}: no such option{hint} ({len(known)} options: python -c \"import pycolmap; "
                               f"print(pycolmap.{type(options).__name__}().summary())\")")  # fmt: skip
    current = getattr(target, leaf)
    if not isinstance(current, _SCALARS):
        raise CalibrationError(f"{where}: {type(current).__name__} options cannot be set from the command line")
    try:
        if isinstance(current, bool):
            low = text.lower()
            if low not in ("true", "false", "1", "0"):
                raise ValueError(text)
            value = low in ("true", "1")
        elif isinstance(current, os.PathLike):
            value = pathlib.Path(text)
        else:
            value = type(current)(text)
        setattr(target, leaf, value)
    except (ValueError, TypeError, AttributeError) as e:
        kind = "path" if isinstance(current, os.PathLike) else type(current).__name__
        raise CalibrationError(f"{where}: {text!r} is not {'an' if kind == 'int' else 'a'} {kind} ({e})") from None


def _option_names(options, prefix: str = "") -> list[str]:
    names = []
    for name, value in _fields(options).items():
        if isinstance(value, _SCALARS):
            names.append(prefix + name)
        elif not prefix and _is_group(value):  # one level of groups
            names += _option_names(value, f"{name}.")
    return names


def run_mapper(db_path, image_dir, work_dir, *, mapper="incremental", n_images: int, seed: int = 0,
               settings: Sequence[str] = (), fixed_intrinsics: bool = False):  # fmt: skip
    """Run the mapper into ``work_dir`` (deleted first); returns the reconstruction with most images.
    ``settings``, ``fixed_intrinsics``: :func:`mapper_options`.

    Raises:
      CalibrationError: a bad setting, no model, or the largest registers fewer than two images.
    """
    pycolmap = require_pycolmap()
    options = mapper_options(mapper, n_images, seed, settings=settings, fixed_intrinsics=fixed_intrinsics)
    fn = pycolmap.incremental_mapping if mapper == "incremental" else pycolmap.global_mapping
    shutil.rmtree(work_dir, ignore_errors=True)
    os.makedirs(work_dir)
    pycolmap.set_random_seed(seed)
    models = fn(str(db_path), str(image_dir), str(work_dir), options)
    models = [m for m in models.values() if m.num_reg_images() > 0]
    if not models:
        why = (
            "it found no pair to start from (one of about 100 verified inliers and a triangulation angle of "
            "several degrees: a small or forward baseline, as in a rectified stereo pair, has too small an angle)"
            if mapper == "incremental"
            else "too few consistent verified matches between them"
        )
        raise CalibrationError(
            f"the {mapper} mapper built no model from {n_images} images: {why}; try more images from other "
            "viewpoints, --pairs exhaustive or --matcher spider"
        )
    best = max(models, key=lambda m: (m.num_reg_images(), m.num_points3D()))
    if best.num_reg_images() < 2:
        raise CalibrationError(f"the {mapper} mapper registered {best.num_reg_images()} image(s): no calibration")
    return best, len(models)


def write_model(reconstruction, sparse_dir) -> str:
    """``sparse_dir/0`` with the model in COLMAP's binary and text formats, replaced atomically."""
    os.makedirs(sparse_dir, exist_ok=True)
    final = os.path.join(sparse_dir, "0")
    with staged_dir(final) as tmp:
        reconstruction.write_binary(tmp)
        reconstruction.write_text(tmp)
    return final
