"""``calibrate``: a folder of images to a COLMAP model (the stages of ``calibrate.py``).

Stages, one function each, in order (each timed, each with a progress bar where it loops): images (list,
check and hash the images, check ``out_dir``), pairs, matching (into the per-pair cache: an interrupted
run resumes, a re-run with other mapping options re-maps without re-matching), keypoints (dense to
sparse, two streaming passes over the cache), database (cameras, images, keypoints, matches),
verification, mapping, scores (``gt_dir``), preview (rendered in memory), then the model, the previews and
``summary.json``. Every stage reads the run's :class:`CalibrationOptions`.

Outputs in ``out_dir``: ``database.db``, ``sparse/0`` (binary and text), ``pairs.txt``, ``matches/``,
the previews ``preview.png`` and ``scene.glb`` (:mod:`spider_jax.sfm.preview`; not with ``preview=False``)
and ``summary.json``. ``sparse/0``, the previews (rendered before anything is replaced, written once
``sparse/0`` is complete) and ``summary.json`` (the last file written) are written atomically (temporary
name, then ``os.replace``) only when a run succeeds, so an interrupted or failed run never leaves a model
or a picture that looks complete; a successful run removes an earlier run's preview file that it did not
write when it replaces that run (``preview=False``, no ``trimesh``), so no preview shows another model.
Finished results are kept: a run into an ``out_dir`` that holds ``summary.json`` or ``sparse/0`` is refused
before anything changes, unless ``overwrite``; then the earlier model, its previews, ``database.db`` and
``pairs.txt`` stay until the new ones are complete (the new database and pairs list are written as
``database.db.new`` / ``pairs.txt.new`` and moved in at the end), so a failed ``overwrite`` run leaves the
earlier model intact. A run into an ``out_dir`` with a match cache and no model (an interrupted
run) resumes: it says so on stderr and matches only the pairs that the cache does not hold for the images'
present contents. Nothing in ``out_dir`` that the tool does not write is removed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import shutil
import sys
import time
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from spider_jax.io import atomic_write_bytes, atomic_write_json
from spider_jax.sfm import CalibrationError
from spider_jax.sfm.cache import MatchCache
from spider_jax.sfm.cameras import camera_groups
from spider_jax.sfm.features import KeypointIndex
from spider_jax.sfm.images import ImageInfo, list_images
from spider_jax.sfm.matching import cached_matches, match_pairs_to_cache
from spider_jax.sfm.pairs import SiftVladDescriptor, SpiderGlobalDescriptor, make_pairs, parse_pairs_spec

RESULTS = ("summary.json", "sparse/0")  # a finished run's; an earlier run's are kept unless overwrite
PREVIEWS = ("preview.png", "scene.glb")  # written after sparse/0, before summary.json (preview=True)
STAGED = ("database.db", "pairs.txt")  # written as NAME.new while an earlier model stays (overwrite)


@dataclasses.dataclass(frozen=True)
class CalibrationOptions:
    """How :func:`calibrate` runs (``calibrate.py``'s options).

    Attributes:
      pairs: ``exhaustive``, ``sequential:K`` or ``retrieval:K``. mapper: ``incremental`` or ``global``.
      camera_mode: which images share a camera: ``auto`` (EXIF make, model, focal length and image
        size; without an EXIF focal length, folder and image size), ``single``, ``per-folder``,
        ``per-image`` (:mod:`spider_jax.sfm.cameras`). single_camera: ``True`` is ``camera_mode='single'``.
      camera_params: COLMAP parameter string of ``camera_model`` (known intrinsics for every image), e.g.
        ``fx,fy,cx,cy`` of PINHOLE; checked before matching (:mod:`spider_jax.sfm.intrinsics`).
      intrinsics: name -> OpenCV ``K`` of known per-image intrinsics (checked the same way).
      refine_intrinsics: let bundle adjustment refine known intrinsics (``camera_params``, ``intrinsics``);
        by default they are held fixed. A ``mapper_options`` setting of a refinement flag wins over both.
      gt_dir: a COLMAP model with the true poses: adds ``scores`` to the summary.
      cell: keypoint cell in pixels (:mod:`spider_jax.sfm.features`); ``None``: :func:`default_cell`.
      min_conf: matches below this confidence are dropped before the keypoints are built.
      batch: pairs per matcher call (SPIDER: one forward of same-size pairs over the data mesh).
      progress: progress bars on stderr (process 0); or a factory ``(total, label) -> bar`` whose bars have
        ``update(n)``, called instead of the stderr bars (the web app's progress, :mod:`spider_jax.app`).
      config: extra entries of the summary's ``config`` and of the match cache's key (e.g. the weights).
      max_error: RANSAC threshold of the verification (pixels).
      rematch: delete the match cache first.
      min_registered: fewer registered images (at most the number of images) is a failure, not a model: a
        two-view model is what spurious matches that pass verification typically give.
      mapper_options: ``NAME=VALUE`` settings of pycolmap's mapper options
        (:func:`spider_jax.sfm.mapping.mapper_options`), checked before matching.
      overwrite: replace the results of an earlier run in ``out_dir`` (kept until the new ones are complete;
        without it such a run is refused and changes nothing). The match cache is reused (``rematch``: not).
      quiet: no progress bars, no notes (resuming, ...) and no COLMAP logging below errors on stderr;
        ``progress=False`` also silences COLMAP's logging.
      preview: write ``preview.png`` and ``scene.glb`` (:mod:`spider_jax.sfm.preview`; the glb needs
        ``trimesh``, else it is skipped with a warning).
    """

    pairs: str = "exhaustive"
    mapper: str = "incremental"
    camera_model: str = "SIMPLE_RADIAL"
    camera_mode: str = "auto"
    single_camera: bool = False
    camera_params: str = ""
    intrinsics: Mapping[str, Any] | None = None
    refine_intrinsics: bool = False
    gt_dir: str | None = None
    cell: float | None = None
    min_conf: float = 0.0
    batch: int = 1
    seed: int = 0
    progress: Any = True  # bool, or a bar factory (see the docstring)
    config: Mapping[str, Any] | None = None
    max_error: float = 4.0
    rematch: bool = False
    min_registered: int = 3
    mapper_options: tuple[str, ...] = ()
    overwrite: bool = False
    quiet: bool = False
    preview: bool = True


def default_cell(matcher_name: str, width: int, height: int) -> float:
    """Keypoint cell in pixels: exact keypoints for SIFT, one pixel for the (fully dense) oracle, and for
    SPIDER ``max(W, H) / 192`` (2.7 px at the matcher's 512 resolution). Tracks form when a cell is hit by
    several pairs; big cells cost accuracy, small ones tracks (docs/CALIBRATION.md, "Accuracy on synthetic
    scenes", measures both)."""
    if matcher_name == "sift":
        return 0.0
    if matcher_name == "oracle":
        return 1.0
    return max(1.0, max(width, height) / 192)


def _progress(enabled):
    if not enabled:
        return None
    if callable(enabled):  # a caller's bar factory
        return enabled
    from spider_jax.matchers import PairProgress

    return PairProgress


@dataclasses.dataclass
class _Run:
    """What every stage reads: the inputs, the options, the images (once listed) and the stage timings."""

    image_dir: Any
    out_dir: Any
    matcher: Any
    opts: CalibrationOptions
    seconds: dict
    progress: Any = None
    images: list[ImageInfo] = dataclasses.field(default_factory=list)
    camera_groups: list = dataclasses.field(default_factory=list)  # [(key, [names])], one per camera
    cameras: dict = dataclasses.field(default_factory=dict)  # the summary's "cameras"
    retrieval: dict | None = None  # the global descriptor of --pairs retrieval:K (the summary's config)
    camera_params: list | None = None  # the parsed --camera-params
    intrinsics: str = "self-calibrated"  # fixed | refined | self-calibrated (intrinsics_mode)
    main: bool = True  # process 0
    staged: bool = False  # an earlier model stays until this run's is complete (overwrite)

    @property
    def names(self) -> list[str]:
        return [im.name for im in self.images]

    def bar(self, total: int, label: str):
        return self.progress(total, label) if self.progress else None

    @contextlib.contextmanager
    def timed(self, stage: str):
        t = time.perf_counter()
        yield
        self.seconds[stage] = time.perf_counter() - t

    @functools.cached_property
    def cache_config(self) -> dict:
        """The matcher's description and ``config``: the match cache's key and the summary's ``config``."""
        return {**self.matcher.describe(), **(self.opts.config or {})}


def calibrate(image_dir, out_dir, matcher, options: CalibrationOptions | None = None, **overrides) -> dict:
    """Run every stage; returns the summary (also written to ``out_dir/summary.json`` by process 0).

    Args:
      matcher: a pair matcher (``match_pairs``, ``describe``, ``name``; see :mod:`spider_jax.sfm.matching`).
      options: :class:`CalibrationOptions` (default: its defaults); ``overrides`` replace its fields, e.g.
        ``calibrate(images, out, matcher, pairs="sequential:3", cell=2.0)``.

    Raises:
      CalibrationError: bad input or a failed stage (the message says which and why); its ``seconds``
        are the timings of the stages that ran (the benchmark reads them).
    """
    opts = dataclasses.replace(options or CalibrationOptions(), **overrides)
    seconds: dict = {}
    run = _Run(image_dir, out_dir, matcher, opts, seconds)
    from spider_jax.sfm.mapping import colmap_logging

    try:
        with colmap_logging(quiet=opts.quiet or not opts.progress):
            return _run_stages(run)
    except CalibrationError as e:
        e.seconds = {k: round(v, 3) for k, v in seconds.items()}
        if run.staged:
            e.args = (f"{e} [the earlier model in {out_dir} is unchanged]",)
        raise


def _run_stages(run: _Run) -> dict:
    import jax

    main = run.main = jax.process_index() == 0
    run.progress = _progress(run.opts.progress if main and not run.opts.quiet else False)
    t_all = time.perf_counter()
    run.images = _images(run, main)
    pair_list = _pairs(run)
    cache, match_stats = _matching(run, pair_list)
    if not main:
        return {}
    keypoints = _keypoints(run, pair_list, cache)
    db = _database(run, pair_list, cache, keypoints.index)
    db_path, ver = _verification(run, db)
    rec, n_models = _mapping(run, db_path, ver, db)
    scores = _scores(run, rec) if run.opts.gt_dir is not None else None
    registered = _registered(run, rec, ver, db, db_path)
    previews = _render_previews(run, rec, scores) if run.opts.preview else {}
    from spider_jax.sfm.mapping import write_model

    model_dir = write_model(rec, os.path.join(run.out_dir, "sparse"))
    run.seconds["total"] = time.perf_counter() - t_all
    counts = {"n_pairs": len(pair_list), "pairs_matched_now": match_stats["matched_now"]}
    counts |= {"pairs_from_cache": match_stats["cached_before"], "raw_matches": keypoints.raw}
    counts |= {"n_keypoints": int(sum(len(k) for k in keypoints.index.keypoints)), **db.feat_stats}
    counts |= {"n_verified_pairs": ver["verified_pairs"], "inlier_matches": ver["inlier_matches"]}
    counts |= {"n_models": n_models, "model": os.path.relpath(model_dir, run.out_dir)}
    summary = _summary(run, rec, registered, counts, keypoints.cells)
    if scores is not None:
        summary["scores"] = scores
    for name in STAGED if run.staged else ():  # this run's database and pairs replace the earlier ones
        if os.path.exists(_out_path(run, name)):
            os.replace(_out_path(run, name), os.path.join(run.out_dir, name))
    summary["preview"] = _write_previews(run, previews)
    atomic_write_json(os.path.join(run.out_dir, "summary.json"), summary)  # last: the run is finished
    return summary


# ---------------------------------------------------------------------------------------------- stages
def _camera_mode(opts: CalibrationOptions) -> str:
    return "single" if opts.single_camera else opts.camera_mode


def _images(run: _Run, main: bool) -> list[ImageInfo]:
    """Check the options, the folder and ``out_dir`` before hours of matching."""
    import jax

    opts, out_dir = run.opts, run.out_dir
    with run.timed("images"):
        _check_out_dir(run)
        parse_pairs_spec(opts.pairs)
        if main:
            from spider_jax.sfm.database import require_pycolmap

            require_pycolmap()
        images = list_images(run.image_dir)
        run.camera_groups = camera_groups(images, _camera_mode(opts), opts.intrinsics)
        if main:  # bad intrinsics or a bad mapper setting fail now, not after the matching
            _check_options(run, images)
    if opts.gt_dir is not None and not os.path.isdir(opts.gt_dir):
        raise CalibrationError(f"--gt {opts.gt_dir}: not a directory")
    os.makedirs(out_dir, exist_ok=True)
    if main and opts.rematch:
        MatchCache.clear(out_dir)
    if jax.process_count() > 1:  # the other hosts write into matches/ only after process 0 cleaned up
        from spider_jax import distributed

        distributed.barrier()
    return images


def _known_intrinsics(opts: CalibrationOptions) -> bool:
    return bool(opts.camera_params or opts.intrinsics)


def _fixed_intrinsics(opts: CalibrationOptions) -> bool:
    return _known_intrinsics(opts) and not opts.refine_intrinsics


def _check_options(run: _Run, images: list[ImageInfo]) -> None:
    """Known intrinsics against the camera model and the images, and the mapper's options."""
    from spider_jax.sfm.intrinsics import check_known_intrinsics, intrinsics_mode
    from spider_jax.sfm.mapping import mapper_options

    opts = run.opts
    if opts.refine_intrinsics and not _known_intrinsics(opts):
        raise CalibrationError("--refine-intrinsics refines given intrinsics (--camera-params); without them "
                               "bundle adjustment self-calibrates them already")  # fmt: skip
    run.camera_params = check_known_intrinsics(opts, images, run.camera_groups)
    options = mapper_options(opts.mapper, len(images), settings=opts.mapper_options,
                             fixed_intrinsics=_fixed_intrinsics(opts))  # fmt: skip
    run.intrinsics = intrinsics_mode(opts, options)


def _check_out_dir(run: _Run) -> None:
    """``out_dir`` is a folder (or not there yet) without finished results, or ``overwrite``: then this run's
    database and pairs list are staged (:data:`STAGED`) until its model is complete. Changes nothing."""
    out_dir = run.out_dir
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise CalibrationError(f"--out {out_dir}: is a file; the output must be a folder (a new one, or one that "
                               "an earlier run wrote)")  # fmt: skip
    earlier = [name for name in RESULTS if os.path.exists(os.path.join(out_dir, name))]
    if earlier and not run.opts.overwrite:
        raise CalibrationError(
            f"--out {out_dir}: holds the results of an earlier run ({', '.join(earlier)}); nothing was changed. "
            "Add --overwrite to replace them once the new model is complete (the match cache is reused; "
            "--rematch as well matches every pair again), or choose another --out folder"
        )
    run.staged = bool(earlier)


def _out_path(run: _Run, name: str) -> str:
    """Where this run writes ``name`` of :data:`STAGED` (``NAME.new`` while an earlier model stays)."""
    return os.path.join(run.out_dir, name + (".new" if run.staged else ""))


def _pairs(run: _Run) -> list[tuple[int, int]]:
    with run.timed("pairs"):
        descriptors = None
        if parse_pairs_spec(run.opts.pairs)[0] == "retrieval":
            from spider_jax.preprocess import load_image

            matcher = run.matcher
            spider = hasattr(matcher, "matcher")  # SPIDER: its pooled encoder; SIFT, the oracle: VLAD on SIFT
            bar = run.bar(len(run.images) * (1 if spider else 2), "retrieval")

            def streamed():  # one image in memory at a time
                for im in run.images:
                    yield load_image(im.path)
                    if bar:
                        bar.update()

            if spider:
                describe = SpiderGlobalDescriptor(matcher.matcher)
            else:  # pass 1 of 2: the visual words, from a bounded sample of the images' features
                describe = SiftVladDescriptor(seed=run.opts.seed).fit(streamed(), n=len(run.images))
            descriptors = [describe(image) for image in streamed()]
            descriptors = np.stack(descriptors)
            run.retrieval = describe.describe()
        return make_pairs(run.opts.pairs, len(run.images), descriptors)


def _matching(run: _Run, pair_list) -> tuple[MatchCache, dict]:
    cache = MatchCache(run.out_dir, run.cache_config)

    def announce(n_cached: int, n_todo: int) -> None:  # process 0: cached pairs, and the first compile
        if not run.main or run.opts.quiet:
            return
        if n_cached:
            what = "replacing the earlier model (--overwrite)" if run.staged else "resuming"
            print(f"{what}: {n_cached} of {len(pair_list)} pairs from the match cache {cache.dir}, {n_todo} to "
                  "match", file=sys.stderr, flush=True)  # fmt: skip
        if n_todo and getattr(run.matcher, "name", "") == "spider":
            print("matching: the first batch compiles SPIDER's pass first (XLA); later batches reuse it",
                  file=sys.stderr, flush=True)  # fmt: skip

    with run.timed("matching"):
        stats = match_pairs_to_cache(run.images, pair_list, run.matcher, cache, batch=run.opts.batch,
                                     seed=run.opts.seed, progress=run.progress, announce=announce)  # fmt: skip
    return cache, stats


class _Keypoints(NamedTuple):
    index: KeypointIndex
    cells: list[float]
    raw: int  # matches read from the cache


def _keypoints(run: _Run, pair_list, cache: MatchCache) -> _Keypoints:
    """Dense to sparse: the first streaming pass over the cache (:class:`KeypointIndex`)."""
    images, opts = run.images, run.opts
    with run.timed("keypoints"):
        if opts.cell is None:
            cells = [default_cell(getattr(run.matcher, "name", "spider"), im.width, im.height) for im in images]
        else:
            cells = [float(opts.cell)] * len(images)
        index = KeypointIndex([im.width for im in images], cells, min_conf=opts.min_conf)
        bar = run.bar(len(pair_list), "keypoints")
        raw = 0
        for i, j in pair_list:
            k0, k1, c = cached_matches(cache, images, i, j)
            raw += len(c)
            index.add(i, j, k0, k1, c)
            if bar:
                bar.update()
        index.finalize()
    return _Keypoints(index, cells, raw)


class _Database(NamedTuple):
    tmp_path: str
    written: list  # the pairs with at least one match
    feat_stats: dict


def _database(run: _Run, pair_list, cache: MatchCache, index: KeypointIndex) -> _Database:
    """Cameras, images, keypoints and matches (the second pass over the cache) into a temporary database,
    removed when this stage fails."""
    db_tmp = os.path.join(run.out_dir, f"database.db.tmp{os.getpid()}")
    with _removed_on_failure(db_tmp):
        with run.timed("database"):
            ids = _create_database(run, db_tmp)
            written, feat_stats = _write_features(run, db_tmp, ids, pair_list, cache, index)
        if not written:
            raise CalibrationError(f"no pair of the {len(run.images)} images has a single match: nothing to calibrate")
    return _Database(db_tmp, written, feat_stats)


@contextlib.contextmanager
def _removed_on_failure(path: str):
    """``path`` (a temporary file) is deleted when the block raises, interrupts included."""
    try:
        yield
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)
        raise


def _create_database(run: _Run, db_tmp: str) -> dict:
    from spider_jax.sfm import database as dbm

    opts, groups = run.opts, run.camera_groups
    params = ",".join(repr(p) for p in run.camera_params) if run.camera_params else opts.camera_params
    ids = dbm.create_database(db_tmp, run.image_dir, run.images, camera_model=opts.camera_model, groups=groups,
                              camera_params=params, intrinsics=opts.intrinsics)  # fmt: skip
    cams = dbm.camera_ids(db_tmp)
    run.cameras = {"mode": _camera_mode(opts), "groups": [
        {"camera_id": cams[names[0]], "model": opts.camera_model, "images": len(names), "key": key}
        for key, names in groups]}  # fmt: skip
    return ids


def _write_features(run: _Run, db_tmp: str, ids: dict, pair_list, cache: MatchCache, index: KeypointIndex):
    from spider_jax.sfm import database as dbm

    images = run.images

    def pair_iter():
        for i, j in pair_list:
            k0, k1, c = cached_matches(cache, images, i, j)
            yield images[i].name, images[j].name, index.pair_matches(i, j, k0, k1, c)

    feat_stats = dbm.write_features(db_tmp, ids, run.names, index.keypoints, pair_iter())
    return feat_stats.pop("written_pairs"), feat_stats


def _verification(run: _Run, db: _Database) -> tuple[str, dict]:
    """Geometric verification; the database moves to its final name."""
    from spider_jax.sfm import database as dbm

    with run.timed("verification"), _removed_on_failure(db.tmp_path):
        pairs_txt = _out_path(run, "pairs.txt")
        ver = dbm.verify(db.tmp_path, pairs_txt, db.written, max_error=run.opts.max_error, seed=run.opts.seed)
        db_path = _out_path(run, "database.db")
        os.replace(db.tmp_path, db_path)
    if ver["verified_pairs"] == 0:
        raise CalibrationError(
            f"no pair of the {len(run.images)} images passed geometric verification ({len(db.written)} pairs had "
            "matches): the images do not overlap, or the matcher failed on them"
        )
    return db_path, ver


def _mapping(run: _Run, db_path: str, ver: dict, db: _Database):
    """``(reconstruction, number of models)`` of the mapper (:func:`spider_jax.sfm.mapping.run_mapper`)."""
    from spider_jax.sfm.mapping import run_mapper

    work = os.path.join(run.out_dir, ".mapping")
    with run.timed("mapping"):
        try:
            rec, n_models = run_mapper(
                db_path,
                run.image_dir,
                work,
                mapper=run.opts.mapper,
                n_images=len(run.images),
                seed=run.opts.seed,
                settings=run.opts.mapper_options,
                fixed_intrinsics=_fixed_intrinsics(run.opts),
            )
        except CalibrationError as e:
            shutil.rmtree(work, ignore_errors=True)
            verified = f"{ver['verified_pairs']} of {len(db.written)} matched pairs verified"
            counts = f"{verified}, {ver['inlier_matches']} inliers"
            raise CalibrationError(f"{e} [{counts}; the database is kept in {db_path}]") from e
        shutil.rmtree(work, ignore_errors=True)
    return rec, n_models


def _scores(run: _Run, rec) -> dict:
    """Rotation/translation errors against the true poses of ``gt_dir``, over the pairs of its images that are
    in the input (``gt_images_left_out``: how many of its images are not, ``gt_images_not_in_input``: which)."""
    from spider_jax.sfm.scores import poses_of, read_model, score_poses

    gt_dir = run.opts.gt_dir
    with run.timed("scores"):
        gt = poses_of(read_model(gt_dir))
        names = set(run.names)
        unknown = sorted(set(gt) - names)
        if len(unknown) == len(gt):
            raise CalibrationError(f"--gt {gt_dir}: none of its {len(gt)} image names is in {run.image_dir}")
        scores = score_poses({n: p for n, p in gt.items() if n in names}, poses_of(rec))
        scores["gt_images_left_out"] = len(unknown)
        scores["gt_images_not_in_input"] = unknown
    return scores


def _registered(run: _Run, rec, ver: dict, db: _Database, db_path: str) -> set[str]:
    """The registered image names; too few (``min_registered``) is a failure, and no model is written."""
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    n, min_registered = len(run.images), run.opts.min_registered
    if len(registered) < min(min_registered, n):
        raise CalibrationError(
            f"only {len(registered)} of {n} images registered (--min-registered {min_registered}): no model written "
            f"[{ver['verified_pairs']} of {len(db.written)} matched pairs verified; the database is kept in {db_path}]"
        )
    return registered


def _render_previews(run: _Run, rec, scores: dict | None) -> dict[str, bytes]:
    """``{name: bytes}`` of :data:`PREVIEWS` (in memory: nothing in ``out_dir`` changes); without ``trimesh``
    only ``preview.png``, and one warning line."""
    from spider_jax.sfm import preview

    with run.timed("preview"):
        scene = preview.reconstruction_arrays(rec, seed=run.opts.seed)
        caption = preview.caption_lines(len(scene.names), len(run.images), rec.num_points3D(),
                                        float(rec.compute_mean_reprojection_error()),
                                        scores["auc30"] if scores else None,
                                        n_cameras=len(set(scene.camera_ids.tolist())))  # fmt: skip
        files = {"preview.png": preview.png_bytes(preview.render_preview(scene, caption, seed=run.opts.seed))}
        try:
            files["scene.glb"] = preview.scene_glb(scene, seed=run.opts.seed)
        except ImportError as e:
            print(f"warning: scene.glb not written: {e.name or 'trimesh'} is not installed (pip install -e "
                  "'.[sfm]'; --no-preview skips the previews)", file=sys.stderr, flush=True)  # fmt: skip
    return files


def _write_previews(run: _Run, files: dict[str, bytes]) -> list[str]:
    """Write the rendered previews atomically; when this run replaces an earlier one (``overwrite``), a preview
    that it did not render is removed (it shows the earlier model). Returns the names written."""
    for name in PREVIEWS:
        path = os.path.join(run.out_dir, name)
        if name in files:
            atomic_write_bytes(path, files[name])
        elif run.staged and os.path.isfile(path) and not os.path.islink(path):  # beside an earlier run's model
            os.remove(path)
    return [name for name in PREVIEWS if name in files]


def _summary(run: _Run, rec, registered: set[str], counts: dict, cells: list[float]) -> dict:
    import jax

    seconds, n, opts = run.seconds, len(run.images), run.opts
    return {
        "registered": len(registered),
        "n_images": n,
        "points3d": rec.num_points3D(),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "throughput": {
            "match_pairs_per_s": counts["pairs_matched_now"] / max(seconds["matching"], 1e-9),
            "keypoints_pairs_per_s": counts["n_pairs"] / max(seconds["keypoints"], 1e-9),
            "mapping_images_per_s": len(registered) / max(seconds["mapping"], 1e-9),
            "total_images_per_s": n / max(seconds["total"], 1e-9),
        },
        "unregistered": sorted(set(run.names) - registered),
        "cameras": run.cameras,
        **counts,
        "config": {
            "pairs": opts.pairs,
            "mapper": opts.mapper,
            "mapper_options": list(opts.mapper_options),
            "camera_model": opts.camera_model,
            "camera_mode": _camera_mode(opts),
            "camera_params": run.camera_params if run.camera_params else ("per image" if opts.intrinsics else None),
            "intrinsics": run.intrinsics,
            "cell": cells[0] if len(set(cells)) == 1 else "per image",
            "min_conf": opts.min_conf,
            "batch": opts.batch,
            "seed": opts.seed,
            "processes": jax.process_count(),
            **({"retrieval": run.retrieval} if run.retrieval else {}),  # not in the match cache's key
            **run.cache_config,
        },
    }
