"""A COLMAP model and depth maps to the fine-tuning layout of :class:`spider_jax.data.sources.GenericPairs`.

    spider-from-colmap MODEL_DIR IMAGE_DIR --depth DEPTH_DIR --out ROOT
    python -m spider_jax.data.from_colmap ...     # the same command (spider_jax.cli.from_colmap)

``MODEL_DIR`` is any COLMAP model (``cameras/images/points3D`` as ``.bin`` or ``.txt``; ``calibrate.py``'s
``OUT/sparse/0`` included), read with pycolmap (the ``sfm`` extra). ``ROOT`` gets, for every registered
image that has a depth map, ``images/<name>`` (a copy or a symlink of the user's file, never modified),
``images/<stem>.npz`` (OpenCV intrinsics, cam2world) and ``images/<stem>.npy`` (float32 z-depth, 0 =
unknown); ``pairs.txt`` (co-visible pairs) and ``from_colmap.json`` (what was done, the scale).

* **Pairs** by co-visibility: ``overlap = shared 3D points / the smaller image's 3D points``; a pair is
  kept when ``--min-shared <= shared`` and ``--min-overlap <= overlap <= --max-overlap`` (too little
  overlap gives no supervision, too much gives no motion).
* **Depth maps** by image name in ``DEPTH_DIR``: COLMAP's MVS maps ``<name>.geometric.bin`` /
  ``<name>.photometric.bin`` (``dense/stereo/depth_maps``), else ``<stem>.npy`` / ``.png`` (uint16 x
  ``--depth-scale``) / ``.exr``, read by :func:`spider_jax.data.sources.read_depth`.
* **Scale.** A COLMAP model is known up to scale. At every observation of a 3D point, the ratio of the
  depth map (nearest pixel) to the point's depth in the model estimates it: ``scale = median``, spread =
  ``1.4826 MAD / median``. External (metric) depth: the poses are scaled by it, so that the depth maps and
  the poses agree; too few points (``--min-points``) or a spread above ``--max-spread`` is an error.
  COLMAP MVS depth is in the model's own scale: the scale is 1, and a measured one further than
  ``--max-spread`` from 1 is an error (maps of another model).
* **Cameras**: SIMPLE_PINHOLE / PINHOLE; SIMPLE_RADIAL / RADIAL / OPENCV with all-zero distortion count as
  pinhole; any other camera is refused (undistort first with ``colmap image_undistorter``, whose
  ``dense/`` folder -- ``images``, ``sparse``, ``stereo/depth_maps`` -- is exactly this command's input).
  COLMAP's principal point has the centre of pixel (0, 0) at (0.5, 0.5): OpenCV's ``cx = cx_colmap - 0.5``.
* **Poses**: COLMAP's ``cam_from_world`` inverted to cam2world (x right, y down, z forward, both).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from typing import NamedTuple

import numpy as np

from spider_jax.data.sources import DEPTH_EXTS, read_depth, read_image
from spider_jax.io import OutputExistsError, atomic_write_json, atomic_write_text, check_output_dir, staged_dir

# COLMAP camera model -> (index of fx, index of fy (= fx for one focal), cx, cy, first distortion index)
PINHOLE_LIKE = {
    "SIMPLE_PINHOLE": (0, 0, 1, 2, 3),
    "PINHOLE": (0, 1, 2, 3, 4),
    "SIMPLE_RADIAL": (0, 0, 1, 2, 3),
    "RADIAL": (0, 0, 1, 2, 3),
    "OPENCV": (0, 1, 2, 3, 4),
}
MVS_SUFFIXES = {"geometric": ".geometric.bin", "photometric": ".photometric.bin"}
SUMMARY_FILE = "from_colmap.json"  # also the mark of a layout this command wrote (--overwrite replaces only those)


class ConversionError(ValueError):
    """The model and depth maps cannot make a consistent layout; the message says why and what to do."""


@dataclasses.dataclass
class View:
    """One registered image: OpenCV ``K``, ``cam2world`` (model scale), its observed 3D points."""

    name: str
    width: int
    height: int
    K: np.ndarray
    cam2world: np.ndarray
    point_ids: np.ndarray  # [n] int64
    xy: np.ndarray  # [n, 2] COLMAP pixel coordinates (centre of pixel (0, 0) at (0.5, 0.5))


def opencv_intrinsics(model: str, params, name: str = "") -> np.ndarray:
    """OpenCV ``K`` of a pinhole-like COLMAP camera; :class:`ConversionError` for distortion or another model."""
    params = np.asarray(params, np.float64)
    if model not in PINHOLE_LIKE:
        raise ConversionError(
            f"camera model {model} of {name or 'an image'} is not supported: undistort the model first "
            "(colmap image_undistorter --input_path MODEL_DIR --image_path IMAGE_DIR --output_path DENSE), "
            "then convert DENSE/sparse with the images of DENSE/images"
        )
    ifx, ify, icx, icy, idist = PINHOLE_LIKE[model]
    if np.any(params[idist:] != 0):
        raise ConversionError(
            f"camera of {name or 'an image'} is {model} with non-zero distortion {params[idist:].tolist()}: "
            "undistort it first (colmap image_undistorter --input_path MODEL_DIR --image_path IMAGE_DIR "
            "--output_path DENSE), then convert DENSE/sparse with the images of DENSE/images"
        )
    return np.array([[params[ifx], 0.0, params[icx] - 0.5], [0.0, params[ify], params[icy] - 0.5], [0.0, 0.0, 1.0]])


def _import_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise ImportError('reading a COLMAP model needs pycolmap: pip install -e ".[sfm]"') from None
    return pycolmap


def read_model(model_dir: str) -> tuple[list[View], dict[int, np.ndarray]]:
    """The registered views (sorted by name) and the 3D points ``{id: xyz}`` of a COLMAP model (.bin / .txt)."""
    pycolmap = _import_pycolmap()
    if not os.path.isdir(model_dir):
        raise FileNotFoundError(f"COLMAP model folder {model_dir} not found")
    try:
        rec = pycolmap.Reconstruction(model_dir)
    except (ValueError, RuntimeError) as err:  # pycolmap's failed checks
        raise ConversionError(f"{model_dir}: not a readable COLMAP model (cameras/images/points3D): {err}") from err
    views = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        K = opencv_intrinsics(cam.model.name, cam.params, image.name)
        w2c = np.eye(4)
        w2c[:3] = np.asarray(image.cam_from_world().matrix(), np.float64)
        obs = [(p.point3D_id, *p.xy) for p in image.points2D if p.has_point3D()]
        obs = np.asarray(obs, np.float64).reshape(-1, 3)
        ids, xy = obs[:, 0].astype(np.int64), obs[:, 1:]
        views.append(View(image.name, int(cam.width), int(cam.height), K, np.linalg.inv(w2c), ids, xy))
    points = {int(i): np.asarray(p.xyz, np.float64) for i, p in rec.points3D.items()}
    return sorted(views, key=lambda v: v.name), points


def find_depth(depth_dir: str, name: str, mvs: str = "geometric") -> tuple[str, str] | None:
    """``(path, kind)`` of an image's depth map (``kind``: ``'mvs'`` or ``'external'``), or None."""
    order = [mvs] + [k for k in MVS_SUFFIXES if k != mvs]
    for kind in order:
        path = os.path.join(depth_dir, name + MVS_SUFFIXES[kind])
        if os.path.isfile(path):
            return path, "mvs"
    stem = os.path.join(depth_dir, os.path.splitext(name)[0])
    for ext in DEPTH_EXTS:
        if os.path.isfile(stem + ext):
            return stem + ext, "external"
    return None


def depth_ratios(view: View, depth: np.ndarray, points: dict[int, np.ndarray]) -> np.ndarray:
    """Depth map / model depth at the view's observations (nearest pixel; both depths > 0)."""
    if len(view.point_ids) == 0:
        return np.zeros(0)
    X = np.stack([points[int(i)] for i in view.point_ids])
    w2c = np.linalg.inv(view.cam2world)
    z = X @ w2c[2, :3] + w2c[2, 3]
    col, row = np.floor(view.xy[:, 0]).astype(np.int64), np.floor(view.xy[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < depth.shape[1]) & (row >= 0) & (row < depth.shape[0])
    d = np.zeros(len(z))
    d[inside] = depth[row[inside], col[inside]]
    ok = (d > 0) & (z > 0) & np.isfinite(d)
    return d[ok] / z[ok]


def robust_scale(ratios: np.ndarray) -> tuple[float, float]:
    """``(median, 1.4826 MAD / median)`` of the ratios."""
    med = float(np.median(ratios))
    return med, float(1.4826 * np.median(np.abs(ratios - med)) / med)


def covisible_pairs(views: list[View], min_shared=30, min_overlap=0.1, max_overlap=0.9, max_pairs=0):
    """``[(i, j, shared, overlap)]`` with ``i < j``, by decreasing overlap then name, filtered as documented."""
    sets = [set(v.point_ids.tolist()) for v in views]
    out = []
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            shared = len(sets[i] & sets[j])
            smaller = min(len(sets[i]), len(sets[j]))
            overlap = shared / smaller if smaller else 0.0
            if shared >= min_shared and min_overlap <= overlap <= max_overlap:
                out.append((i, j, shared, overlap))
    out.sort(key=lambda p: (-p[3], p[0], p[1]))
    return out[:max_pairs] if max_pairs else out


def _check_out(out: str, inputs: list[str], overwrite: bool) -> None:
    out_abs = os.path.realpath(out)
    for d in inputs:
        d_abs = os.path.realpath(d)
        if d_abs == out_abs or d_abs.startswith(out_abs + os.sep):
            raise ConversionError(f"--out {out} would contain the input {d}: choose another folder")
    try:  # a new or empty folder, or with --overwrite an earlier layout (its from_colmap.json): nothing else
        check_output_dir(out, overwrite=overwrite, marker=SUMMARY_FILE, what="from_colmap layout", empty_ok=True)
    except OutputExistsError as e:
        raise ConversionError(f"--out {e}") from None


@dataclasses.dataclass(frozen=True)
class ConversionOptions:
    """How :func:`convert` runs (the command's options, module docstring).

    Attributes:
      link: ``copy`` or ``symlink``: how the images get into ``out``.
      mvs: the preferred COLMAP MVS depth map, ``geometric`` or ``photometric``.
      depth_scale: metres per unit of 16-bit ``.png`` depth.
      min_shared, min_overlap, max_overlap: the co-visibility filter of a pair; max_pairs: keep the N most
        overlapping pairs (0: all).
      min_points: fewest observations of 3D points on valid depth for the scale; max_spread: largest relative
        MAD of the scale (and, for MVS depth, largest distance of the measured scale from 1).
      overwrite: replace an earlier layout at ``out`` (one with ``from_colmap.json``); any other non-empty
        folder or a file is refused even so.
    """

    link: str = "copy"
    mvs: str = "geometric"
    depth_scale: float = 1e-3
    min_shared: int = 30
    min_overlap: float = 0.1
    max_overlap: float = 0.9
    max_pairs: int = 0
    min_points: int = 100
    max_spread: float = 0.1
    overwrite: bool = False


class _Depths(NamedTuple):
    """The views with a depth map, their depth files, the depth/model ratios of the scale, the depth kind."""

    views: list[View]
    paths: list[str]
    ratios: np.ndarray
    kind: str
    without: list[str]  # names of the registered images without a depth map


class _Scale(NamedTuple):
    scale: float  # what the poses are multiplied by
    measured: float
    spread: float


def convert(
    model_dir: str,
    image_dir: str,
    depth_dir: str,
    out: str,
    options: ConversionOptions | None = None,
    *,
    log=print,
    **overrides,
) -> dict:
    """Write the layout (module docstring) into ``out``; returns the summary written to ``from_colmap.json``.

    ``options``: :class:`ConversionOptions` (default: its defaults); ``overrides`` replace its fields, e.g.
    ``convert(model, images, depth, out, max_overlap=1.0, link="symlink")``.
    """
    opts = dataclasses.replace(options or ConversionOptions(), **overrides)
    views, points = _read_inputs(model_dir, image_dir, depth_dir, out, opts)
    depths = _depth_maps(views, points, depth_dir, opts)
    scale = _scale(depths, opts)
    pairs = _pairs(depths.views, opts)
    summary = _summary((model_dir, image_dir, depth_dir), len(views), depths, scale, pairs, opts)
    _write_layout(out, image_dir, depths, scale.scale, pairs, summary, opts)
    log(
        f"{len(depths.views)}/{len(views)} images with depth ({depths.kind}), {len(pairs)} pairs (overlap "
        f"{summary['overlap_range'][0]:.2f}-{summary['overlap_range'][1]:.2f}); scale {scale.scale:.6g} "
        f"(measured {scale.measured:.6g}, spread {scale.spread:.3g} over {len(depths.ratios)} observations) -> {out}"
    )
    return summary


def _read_inputs(model_dir, image_dir, depth_dir, out, opts: ConversionOptions):
    """The checked options and ``out``, then the model's registered views and 3D points (:func:`read_model`)."""
    if opts.link not in ("copy", "symlink"):
        raise ValueError(f"link must be 'copy' or 'symlink', got {opts.link!r}")
    _check_out(out, [model_dir, image_dir, depth_dir], opts.overwrite)
    views, points = read_model(model_dir)
    if not views:
        raise ConversionError(f"{model_dir}: the model has no registered image")
    return views, points


def _depth_maps(views: list[View], points: dict[int, np.ndarray], depth_dir: str, opts: ConversionOptions) -> _Depths:
    """The views with a depth map, checked against the image size, and the ratios of the scale. One depth map
    in memory at a time (read again when written)."""
    kept, depth_paths, ratios, kinds, no_depth = [], [], [], set(), []
    for v in views:
        if any(c.isspace() for c in v.name):
            raise ConversionError(f"image name {v.name!r} has white space (pairs.txt separates names by spaces)")
        found = find_depth(depth_dir, v.name, opts.mvs)
        if found is None:
            no_depth.append(v.name)
            continue
        path, kind = found
        depth = read_depth(path, opts.depth_scale)
        if depth.shape != (v.height, v.width):
            raise ConversionError(
                f"{path}: depth map {depth.shape[1]}x{depth.shape[0]} differs from the camera's {v.width}x{v.height} "
                "(compute the depth maps at the image size: patch_match_stereo --PatchMatchStereo.max_image_size -1)"
            )
        kept.append(v)
        depth_paths.append(path)
        ratios.append(depth_ratios(v, depth, points))
        kinds.add(kind)
    if not kept:
        raise ConversionError(
            f"no depth map in {depth_dir} for any of the {len(views)} images (looked for <name>.geometric.bin, "
            f"<name>.photometric.bin, <stem>{{{','.join(DEPTH_EXTS)}}})"
        )
    if len(kinds) > 1:
        raise ConversionError(f"{depth_dir} mixes COLMAP MVS depth maps with other depth files: use one kind")
    return _Depths(kept, depth_paths, np.concatenate(ratios), kinds.pop(), no_depth)


def _scale(depths: _Depths, opts: ConversionOptions) -> _Scale:
    """The model-to-depth scale (module docstring), checked; 1 for COLMAP MVS depth."""
    ratios, min_points, max_spread = depths.ratios, opts.min_points, opts.max_spread
    if len(ratios) < min_points:
        raise ConversionError(
            f"only {len(ratios)} observations of 3D points fall on valid depth (--min-points {min_points}): the scale "
            "between the model and the depth maps cannot be estimated"
        )
    measured, spread = robust_scale(ratios)
    if spread > max_spread:
        raise ConversionError(
            f"the depth maps and the model do not agree: depth/model ratio {measured:.4g} with a relative spread "
            f"of {spread:.3g} over {len(ratios)} observations (--max-spread {max_spread}); are these the depth maps of "
            "these images, at this image size?"
        )
    if depths.kind == "mvs" and abs(measured - 1) > max_spread:
        raise ConversionError(
            f"COLMAP MVS depth maps should be in the model's own scale, but depth/model = {measured:.4g} "
            f"(spread {spread:.3g}): were they computed from another model?"
        )
    return _Scale(1.0 if depths.kind == "mvs" else measured, measured, spread)


def _pairs(kept: list[View], opts: ConversionOptions) -> list[tuple[int, int, int, float]]:
    """:func:`covisible_pairs` of the kept views (at least one), whose stems must differ."""
    pairs = covisible_pairs(kept, opts.min_shared, opts.min_overlap, opts.max_overlap, opts.max_pairs)
    if not pairs:
        raise ConversionError(
            f"no image pair passes the co-visibility filter (--min-shared {opts.min_shared}, --min-overlap "
            f"{opts.min_overlap}, --max-overlap {opts.max_overlap}) among {len(kept)} images"
        )
    stems = {}
    for v in kept:
        stem = os.path.splitext(v.name)[0]
        if stem in stems:
            raise ConversionError(f"images {stems[stem]} and {v.name} share the stem {stem} (one camera/depth file)")
        stems[stem] = v.name
    return pairs


def _summary(inputs, registered: int, depths: _Depths, scale: _Scale, pairs, opts: ConversionOptions) -> dict:
    """``from_colmap.json``: the ``(model, images, depth)`` folders, the counts, the scale, the options."""
    model_dir, image_dir, depth_dir = inputs
    return {
        "model": os.path.abspath(model_dir),
        "images": os.path.abspath(image_dir),
        "depth": os.path.abspath(depth_dir),
        "depth_kind": depths.kind,
        "registered": registered,
        "written": len(depths.views),
        "without_depth": depths.without,
        "pairs": len(pairs),
        "overlap_range": [min(p[3] for p in pairs), max(p[3] for p in pairs)],
        "scale": scale.scale,
        "measured_scale": scale.measured,
        "scale_spread": scale.spread,
        "scale_points": len(depths.ratios),
        "options": {k: v for k, v in dataclasses.asdict(opts).items() if k != "overwrite"},
    }


def _write_layout(out: str, image_dir: str, depths: _Depths, scale: float, pairs, summary: dict, opts) -> None:
    """Images, cameras (poses times ``scale``), depth, ``pairs.txt`` and ``from_colmap.json`` into a temporary
    folder beside ``out``, which then replaces ``out``."""
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    try:  # the rule is checked again at the swap: --out may have appeared meanwhile
        with staged_dir(out, overwrite=opts.overwrite, marker=SUMMARY_FILE, empty_ok=True) as tmp:
            _write_views(tmp, image_dir, depths, scale, opts)
            lines = [f"images/{depths.views[i].name} images/{depths.views[j].name}" for i, j, _, _ in pairs]
            atomic_write_text(os.path.join(tmp, "pairs.txt"), "\n".join(lines) + "\n")
            atomic_write_json(os.path.join(tmp, SUMMARY_FILE), summary)
    except OutputExistsError as e:
        raise ConversionError(f"--out {e}") from None


def _write_views(tmp: str, image_dir: str, depths: _Depths, scale: float, opts) -> None:
    """Each view's image (copy or link), its cameras (pose times ``scale``) and its depth map under ``tmp``."""
    for v, depth_path in zip(depths.views, depths.paths):
        src = os.path.join(image_dir, v.name)
        image = read_image(src)  # SampleError names a missing or broken image
        if image.shape[:2] != (v.height, v.width):
            raise ConversionError(f"{src}: image {image.shape[1]}x{image.shape[0]}, camera {v.width}x{v.height}")
        dst = os.path.join(tmp, "images", v.name)
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        if opts.link == "symlink":
            os.symlink(os.path.abspath(src), dst)
        else:
            shutil.copy2(src, dst)
        T = v.cam2world.copy()
        T[:3, 3] *= scale
        stem = os.path.splitext(dst)[0]
        np.savez(stem + ".npz", intrinsics=v.K, cam2world=T)
        depth = read_depth(depth_path, opts.depth_scale)
        np.save(stem + ".npy", np.where(depth > 0, depth, 0).astype(np.float32))


if __name__ == "__main__":  # python -m spider_jax.data.from_colmap: the command lives in spider_jax.cli
    from spider_jax.cli.from_colmap import main

    raise SystemExit(main())
