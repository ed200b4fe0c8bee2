"""Known intrinsics (``calibrate.py --camera-params``, ``CalibrationOptions.intrinsics``), checked before any
matching against the camera model's parameters as pycolmap 4.2.1 lists them (``Camera.params_info``,
``focal_length_idxs``, ``principal_point_idxs``): their count, that they are finite numbers, focal lengths
above zero and a principal point inside every image of the camera (COLMAP's pixel convention: the image
spans ``[0, W] x [0, H]``, pixel centres at ``+0.5``).

Known intrinsics are held fixed by the mapper's bundle adjustment unless ``refine_intrinsics``
(:func:`spider_jax.sfm.mapping.mapper_options`); :func:`intrinsics_mode` says which the options gave.
"""

from __future__ import annotations

import math

from spider_jax.sfm import CalibrationError
from spider_jax.sfm.database import CAMERA_MODELS, params_from_K, require_pycolmap


def model_params(model: str) -> tuple[list[str], list[int], list[int]]:
    """``(parameter names, focal length indices, principal point indices)`` of a COLMAP camera model."""
    if model not in CAMERA_MODELS:
        raise CalibrationError(f"--camera-model {model!r}: use one of {CAMERA_MODELS}")
    cam = require_pycolmap().Camera.create_from_model_name(0, model, 1.0, 1, 1)
    names = [s.strip() for s in cam.params_info.split(",")]
    return names, list(cam.focal_length_idxs()), list(cam.principal_point_idxs())


def _order(model: str) -> str:
    names = model_params(model)[0]
    return f"--camera-params for {model} are {','.join(names)} ({len(names)} numbers)"


def parse_camera_params(model: str, text: str) -> list[float]:
    """The numbers of a ``--camera-params`` string, as many as ``model`` has (finite, focal lengths > 0).

    Raises:
      CalibrationError: naming the model's parameter order, e.g. ``--camera-params for PINHOLE are
        fx,fy,cx,cy (4 numbers), got 3: 700,320,240``.
    """
    names, focal, _ = model_params(model)
    fields = [f.strip() for f in text.split(",")]
    if len(fields) != len(names):
        raise CalibrationError(f"{_order(model)}, got {len(fields)}: {text}")
    try:
        params = [float(f) for f in fields]
    except ValueError:
        bad = next(f for f in fields if not _is_number(f))
        raise CalibrationError(f"{_order(model)}, got {bad!r}, not a number: {text}") from None
    if not all(math.isfinite(p) for p in params):
        raise CalibrationError(f"{_order(model)}, got a value that is not finite: {text}")
    for i in focal:
        if params[i] <= 0:
            raise CalibrationError(f"{_order(model)}: the focal length {names[i]}={params[i]:g} must be > 0")
    return params


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def check_principal_point(model: str, params, sizes, where: str) -> None:
    """The principal point of ``params`` lies inside every ``(width, height)`` of ``sizes``."""
    names, _, pp = model_params(model)
    cx, cy = params[pp[0]], params[pp[1]]
    for w, h in sizes:
        if not (0 < cx < w and 0 < cy < h):
            raise CalibrationError(
                f"{where}: the principal point {names[pp[0]]},{names[pp[1]]} = {cx:g},{cy:g} is outside the "
                f"{w}x{h} image ({_order(model)})"
            )


def check_known_intrinsics(opts, images, groups) -> list[float] | None:
    """Check ``opts.camera_params`` (every camera group's image sizes) and ``opts.intrinsics`` (each image's
    ``K``) against ``opts.camera_model``; returns the parsed ``camera_params`` (``None`` when not given).

    Raises:
      CalibrationError: a bad count, a non-number, a focal length <= 0, a principal point outside an image,
        or a ``K`` of an image that is not in the folder.
    """
    model, params = opts.camera_model, None
    if opts.camera_params:
        params = parse_camera_params(model, opts.camera_params)
        check_principal_point(model, params, sorted({(im.width, im.height) for im in images}), "--camera-params")
    if opts.intrinsics:
        sizes = {im.name: (im.width, im.height) for im in images}
        for name, K in opts.intrinsics.items():
            if name not in sizes:
                raise CalibrationError(f"intrinsics: {name!r} is not an image of the folder")
            p = params_from_K(K, model)
            where = f"intrinsics of {name}"
            names, focal, _ = model_params(model)
            if not all(math.isfinite(v) for v in p) or any(p[i] <= 0 for i in focal):
                raise CalibrationError(f"{where}: K needs finite values and focal lengths > 0, got {p}")
            check_principal_point(model, p, [sizes[name]], where)
    return params


def intrinsics_mode(opts, mapper_opts) -> str:
    """``fixed``, ``refined`` (known intrinsics that the mapper's options let bundle adjustment move) or
    ``self-calibrated`` (none given), read from the final mapper options (``--mapper-option`` included)."""
    if not (opts.camera_params or opts.intrinsics):
        return "self-calibrated"
    return "refined" if any(refine_flags(mapper_opts).values()) else "fixed"


def refine_flags(mapper_opts) -> dict:
    """``{focal_length, principal_point, extra_params: bool}``: what bundle adjustment refines under these
    pycolmap options (incremental: ``ba_refine_*``; global: ``mapper.bundle_adjustment.refine_*``)."""
    keys = ("focal_length", "principal_point", "extra_params")
    if hasattr(mapper_opts, "ba_refine_focal_length"):
        return {k: bool(getattr(mapper_opts, f"ba_refine_{k}")) for k in keys}
    ba = mapper_opts.mapper.bundle_adjustment
    return {k: bool(getattr(ba, f"refine_{k}")) for k in keys}


def hold_fixed(mapper_opts) -> None:
    """Bundle adjustment leaves the intrinsics as they are (both mappers' options, in place)."""
    keys = ("focal_length", "principal_point", "extra_params")
    if hasattr(mapper_opts, "ba_refine_focal_length"):
        for k in keys:
            setattr(mapper_opts, f"ba_refine_{k}", False)
    else:
        for k in keys:
            setattr(mapper_opts.mapper.bundle_adjustment, f"refine_{k}", False)
