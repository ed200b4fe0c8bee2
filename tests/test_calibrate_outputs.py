"""calibrate.py's outputs across runs: a finished model is kept (refused without ``--overwrite``, replaced
atomically with it), an interrupted run resumes and says so, the match cache is bound to the images'
contents, ``--out`` must be a folder, ``--gt`` scores only the input's images, ``--quiet`` silences COLMAP.

The CLI runs in-process with the synthetic oracle matcher in place of SIFT/SPIDER (12 views, 96x128, 66
exhaustive pairs): the behaviour under test is the pipeline's, not the matcher's.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil

import numpy as np
import pytest

from spider_jax.sfm import CalibrationError

pycolmap = pytest.importorskip("pycolmap")

N_VIEWS, N_PAIRS = 12, 66
GLOG_LINE = re.compile(r"^[IW]\d{4}", re.M)  # COLMAP's glog INFO / WARNING lines ("I20251225 01:23:45 ...")


def _oracle_cli(monkeypatch, matcher, argv) -> int:
    """``calibrate.py ARGV`` with ``matcher`` as the pair matcher."""
    import calibrate as cli
    from spider_jax.sfm import matching

    monkeypatch.setattr(matching, "make_calibration_matcher", lambda *a, **kw: (matcher, {}))
    return cli.main(argv)


def _argv(images, out, *extra) -> list[str]:
    return [str(images), "--out", str(out), "--camera-model", "PINHOLE", "--single-camera", "--cell", "4",
            "--batch", "4", *extra]  # fmt: skip


def _snapshot(root) -> dict:
    """Every file and folder under ``root``: bytes digest, size and mtime (folders: their listing)."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        out[os.path.relpath(dirpath, root)] = sorted(dirs + files)
        for f in files:
            path = os.path.join(dirpath, f)
            st = os.stat(path)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, root)] = (hashlib.sha1(fh.read()).hexdigest(), st.st_size, st.st_mtime_ns)
    return out


class _NeverCalled:
    name = "oracle"

    def __init__(self, oracle):
        self.describe = oracle.describe

    def match_pairs(self, pairs, keys=None):
        raise AssertionError("every pair is in the match cache")


def test_finished_out_is_refused_and_left_unchanged(scene12, tmp_path, monkeypatch, capsys):
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    out = tmp_path / "out"
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), _argv(root / "images", out, "--no-progress")) == 0
    assert (out / "summary.json").exists() and (out / "sparse" / "0" / "images.bin").exists()
    before = _snapshot(out)
    capsys.readouterr()
    for extra in ((), ("--rematch",)):  # --rematch alone does not permit replacing a finished model either
        argv = _argv(root / "images", out, "--no-progress", *extra)
        assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), argv) == 2
        err = capsys.readouterr().err
        assert "holds the results of an earlier run" in err and "--overwrite" in err, err
        assert _snapshot(out) == before
    with pytest.raises(CalibrationError, match="--overwrite"):
        calibrate(root / "images", out, OracleMatcher(s, stride=4), cell=4.0, progress=False)
    assert _snapshot(out) == before


def test_interrupted_run_resumes_and_says_so(scene12, tmp_path, monkeypatch, capsys):
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    out = tmp_path / "out"

    class Interrupted(OracleMatcher):
        calls = 0

        def match_pairs(self, pairs, keys=None):
            Interrupted.calls += 1
            if Interrupted.calls > 2:
                raise KeyboardInterrupt
            return super().match_pairs(pairs, keys)

    with pytest.raises(KeyboardInterrupt):
        _oracle_cli(monkeypatch, Interrupted(s, stride=4), _argv(root / "images", out, "--no-progress"))
    assert not (out / "summary.json").exists() and not (out / "sparse" / "0").exists()
    capsys.readouterr()
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), _argv(root / "images", out, "--no-progress")) == 0
    err = capsys.readouterr().err
    assert f"resuming: 8 of {N_PAIRS} pairs from the match cache {out / 'matches'}, {N_PAIRS - 8} to match" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs_from_cache"] == 8 and summary["pairs_matched_now"] == N_PAIRS - 8
    assert summary["registered"] == N_VIEWS


def test_overwrite_replaces_the_model_keeps_the_cache_and_a_failed_one_keeps_the_old(scene12, tmp_path, monkeypatch,
                                                                                    capsys):  # fmt: skip
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    out = tmp_path / "out"
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), _argv(root / "images", out, "--no-progress")) == 0
    cache_before = {k: v for k, v in _snapshot(out).items() if k.startswith("matches")}
    old = _snapshot(out)
    capsys.readouterr()
    argv = _argv(root / "images", out, "--no-progress", "--overwrite", "--mapper-option", "init_min_tri_angle=8")
    assert _oracle_cli(monkeypatch, _NeverCalled(OracleMatcher(s, stride=4)), argv) == 0
    err = capsys.readouterr().err
    assert f"replacing the earlier model (--overwrite): {N_PAIRS} of {N_PAIRS} pairs from the match cache" in err
    new = _snapshot(out)
    assert {k: v for k, v in new.items() if k.startswith("matches")} == cache_before
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["mapper_options"] == ["init_min_tri_angle=8"] and summary["pairs_from_cache"] == N_PAIRS
    assert new["summary.json"] != old["summary.json"] and new[os.path.join("sparse", "0", "images.bin")][2] > 0
    assert not [k for k in new if k.endswith((".new", ".tmp")) or ".old" in k or ".mapping" in k], sorted(new)

    # A failed --overwrite run (no initial pair has 10^6 inliers) leaves the earlier model, its database and
    # pairs list as they were.
    argv = _argv(root / "images", out, "--no-progress", "--overwrite", "--mapper-option",
                 "mapper.init_min_num_inliers=1000000")  # fmt: skip
    assert _oracle_cli(monkeypatch, _NeverCalled(OracleMatcher(s, stride=4)), argv) == 2
    err = capsys.readouterr().err
    assert "built no model" in err and "the earlier model in" in err and "is unchanged" in err, err
    after = _snapshot(out)
    kept = ["summary.json", "database.db", "pairs.txt"] + [k for k in new if k.startswith("sparse")]
    assert {k: after[k] for k in kept} == {k: new[k] for k in kept}
    assert "database.db.new" in after  # the failed run's database, for a look at its matches


def test_changed_images_rematch_exactly_their_pairs(scene12, tmp_path):
    """Two of 12 images replaced by other contents under the same names and size: the cache serves the 45
    pairs of the 10 unchanged ones, the 21 pairs with a changed image are matched again."""
    from PIL import Image

    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    images = tmp_path / "images"
    shutil.copytree(root / "images", images)
    out = tmp_path / "out"
    kw = dict(cell=4.0, camera_model="PINHOLE", single_camera=True, progress=False, batch=4)
    # Every pair matched, then the mapper fails: a cache without a model.
    with pytest.raises(CalibrationError, match="built no model"):
        calibrate(images, out, OracleMatcher(s, stride=4), mapper_options=("mapper.init_min_num_inliers=1000000",),
                  **kw)  # fmt: skip
    changed = [s.names[3], s.names[8]]
    for name in changed:
        a = np.array(Image.open(images / name))
        a[10:20, 10:20] = 255 - a[10:20, 10:20]
        Image.fromarray(a).save(images / name)

    seen = []

    class Recording(OracleMatcher):
        def match_pairs(self, pairs, keys=None):
            seen.extend(tuple(sorted(os.path.basename(p) for p in (q.image0, q.image1))) for q in pairs)
            return super().match_pairs(pairs, keys)

    summary = calibrate(images, out, Recording(s, stride=4), **kw)
    assert summary["pairs_from_cache"] == 45 and summary["pairs_matched_now"] == 21
    assert len(seen) == 21 and all(set(p) & set(changed) for p in seen)
    assert summary["registered"] == N_VIEWS


def test_match_cache_entries_carry_the_image_digests(tmp_path):
    from spider_jax.sfm.cache import MatchCache
    from spider_jax.sfm.images import file_digest, list_images

    rng = np.random.default_rng(0)
    from PIL import Image

    for k in range(2):
        Image.fromarray(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)).save(tmp_path / f"{k}.png")
    a, b = list_images(tmp_path)
    assert a.digest == file_digest(a.path) and len(a.digest) == 32 and a.digest != b.digest
    cache = MatchCache(tmp_path / "out", {"matcher": "test"})
    k = np.zeros((3, 2), np.float32)
    cache.put("x", "y", k, k, np.ones(3), digests=(a.digest, b.digest))
    assert cache.has("x", "y", (a.digest, b.digest)) and cache.has("x", "y")
    assert not cache.has("x", "y", (b.digest, a.digest))
    with pytest.raises(CalibrationError, match="other contents"):
        cache.get("x", "y", (a.digest, "0" * 32))
    cache.put("x", "z", k, k, np.ones(3))  # an entry without digests (an older cache) is missing to a check
    assert cache.has("x", "z") and not cache.has("x", "z", (a.digest, b.digest))
    (tmp_path / "out" / "matches" / "notes.txt").write_text("mine")
    assert MatchCache.clear(tmp_path / "out") == 3  # the two entries and config.json; notes.txt stays
    assert os.listdir(tmp_path / "out" / "matches") == ["notes.txt"]


def test_sift_feature_cache_is_keyed_by_contents(tmp_path):
    from spider_jax.sfm.matching import CachedSiftMatcher
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    s = make_multiview_scene(2, H=96, W=128, seed=0)
    p0, p1 = write_scene(s, tmp_path)
    m = CachedSiftMatcher()
    k0, _ = m._features(p0)
    shutil.copy(p1, p0)  # another image under the same path
    np.testing.assert_array_equal(m._features(p0)[0], m._features(p1)[0])
    assert len(m._lru) == 2 and not np.array_equal(m._features(p0)[0], k0)
    # In a run, the jobs carry the digests of the run's listing: the features are keyed by them, not rehashed.
    from spider_jax.sfm.images import file_digest
    from spider_jax.sfm.matching import PairJob

    m = CachedSiftMatcher()
    m.match_pairs([PairJob("a b", p0, p1, digest0="d0", digest1="d1")], None)
    assert set(m._lru) == {"d0", "d1"} and file_digest(p0) not in m._lru


def test_out_that_is_a_file_is_a_clean_error(scene12, tmp_path, monkeypatch, capsys):
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    out = tmp_path / "out.txt"
    out.write_text("not a folder")
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), _argv(root / "images", out, "--no-progress")) == 2
    err = capsys.readouterr().err
    assert "must be a folder" in err and "Errno" not in err, err
    assert out.read_text() == "not a folder"


def test_gt_scores_only_the_input_images(scene12, tmp_path, monkeypatch, capsys):
    """A ground truth of 12 images, an input of 5 of them: the scores are over the 10 pairs of the 5 (all
    right with the oracle), not the GT's 66 with 56 failures; the JSON line says 7 were left out."""
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    five = tmp_path / "five"
    five.mkdir()
    for name in s.names[:5]:
        os.symlink(root / "images" / name, five / name)
    argv = _argv(five, tmp_path / "out", "--no-progress", "--gt", str(root / "gt"))
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), argv) == 0
    line = json.loads(capsys.readouterr().out.splitlines()[0])
    assert line["gt_images_left_out"] == 7 and line["rra5"] == 100.0 and line["auc30"] > 90, line
    scores = json.loads((tmp_path / "out" / "summary.json").read_text())["scores"]
    assert scores["n_pairs"] == 10 and scores["n_gt_images"] == 5 and scores["gt_images_not_in_input"] == s.names[5:]


def test_quiet_silences_colmap_logging(scene12, tmp_path, monkeypatch, capfd):
    """COLMAP's glog lines reach stderr (the file descriptor: capfd) by default, and not with ``--quiet`` or
    ``--no-progress``; the process's log level is restored afterwards."""
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    out = tmp_path / "out"
    level = pycolmap.logging.minloglevel
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), _argv(root / "images", out, "--quiet")) == 0
    quiet = capfd.readouterr().err
    assert not GLOG_LINE.findall(quiet) and "resuming" not in quiet, quiet[-2000:]
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), _argv(root / "images", out, "--overwrite")) == 0
    loud = capfd.readouterr().err
    assert len(GLOG_LINE.findall(loud)) > 10, loud[-2000:]
    assert pycolmap.logging.minloglevel == level
    argv = _argv(root / "images", out, "--overwrite", "--no-progress")
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), argv) == 0
    assert not GLOG_LINE.findall(capfd.readouterr().err)


def test_spider_compile_is_announced(scene12, tmp_path, monkeypatch, capsys):
    """The first SPIDER batch compiles for tens of seconds: a note says so first, and not with ``--quiet``."""
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12

    class LooksLikeSpider(OracleMatcher):
        name = "spider"

    note = "the first batch compiles SPIDER's pass first"
    assert _oracle_cli(monkeypatch, LooksLikeSpider(s, stride=4), _argv(root / "images", tmp_path / "a",
                                                                        "--no-progress")) == 0  # fmt: skip
    assert note in capsys.readouterr().err
    assert _oracle_cli(monkeypatch, LooksLikeSpider(s, stride=4), _argv(root / "images", tmp_path / "b",
                                                                        "--quiet")) == 0  # fmt: skip
    assert note not in capsys.readouterr().err
