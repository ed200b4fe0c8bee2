"""A run killed mid-write resumes (issue 21.3): a torn last line of ``metrics.jsonl``, a match cache
entry cut short or a stray temporary of a killed writer, an orbax step killed before it was committed.

Orbax 0.12.13 on a POSIX file system writes a step into ``<step>.orbax-checkpoint-tmp-<n>`` and renames
it to ``<step>`` when complete: a step killed mid-write is such a directory, which ``latest_step`` skips,
so the trainer resumes from the previous complete step (``tests/test_train.py::test_killed_run_resumes_identically``
plants such a directory and a torn metrics line in its killed run, sharing that file's training compile). A
*committed* step that cannot be read (data lost after the rename) is skipped by
:func:`spider_jax.train.resume.restore_latest_intact`.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from spider_jax.sfm.cache import MatchCache
from spider_jax.train import trainer


def _rows(path):
    return [json.loads(line) for line in open(path)]


def test_truncate_log_drops_a_torn_last_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    rows = [{"step": s, "split": "train", "loss": 1.0 / s} for s in range(1, 6)]
    text = "".join(json.dumps(r) + "\n" for r in rows)
    path.write_text(text + '{"step": 6, "split": "tra')  # killed mid-write
    trainer._truncate_log(str(tmp_path), 4)
    assert _rows(path) == rows[:4]
    path.write_text(text + '{"step": 6, "split": "tra')
    trainer._truncate_log(str(tmp_path), 10)  # every complete row is kept
    assert _rows(path) == rows
    path.write_text(text[:-1])  # cut right after the last "}": complete, kept, newline restored
    trainer._truncate_log(str(tmp_path), 10)
    assert path.read_text() == text
    assert [f for f in os.listdir(tmp_path) if f != "metrics.jsonl"] == []  # atomic: no temporary left


def _entry(cache, k):
    rng = np.random.default_rng(k)
    return rng.uniform(0, 100, (7, 2)), rng.uniform(0, 100, (7, 2)), rng.uniform(0, 1, 7)


def test_cache_entry_cut_short_is_missing(tmp_path):
    cache = MatchCache(tmp_path, {"matcher": "test"})
    for k in range(3):
        cache.put(f"a{k}", f"b{k}", *_entry(cache, k))
    path = cache.path("a1", "b1")
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    open(cache.path("a2", "b2"), "wb").close()  # a zero-length file (data lost in a crash)
    stray = cache.path("a0", "b0") + ".tmp12345"
    with open(stray, "wb") as f:
        f.write(b"PK\x03\x04 half an entry")
    cache = MatchCache(tmp_path, {"matcher": "test"})  # resume
    assert cache.has("a0", "b0") and not cache.has("a1", "b1") and not cache.has("a2", "b2")
    np.testing.assert_array_equal(cache.get("a0", "b0")[0], np.float32(_entry(cache, 0)[0]))
    cache.put("a1", "b1", *_entry(cache, 1))
    assert cache.has("a1", "b1")
    os.utime(stray, (0, 0))  # an hour-old temporary belongs to a killed writer: the next run removes it
    MatchCache(tmp_path, {"matcher": "test"})
    assert not os.path.exists(stray)


def test_match_resume_rematches_a_torn_entry(tmp_path):
    from spider_jax.sfm.images import list_images
    from spider_jax.sfm.matching import match_pairs_to_cache
    from spider_jax.sfm.pairs import exhaustive_pairs
    from spider_jax.testing.scenes import OracleMatcher, make_multiview_scene, write_scene

    s = make_multiview_scene(4, H=48, W=64, seed=0, supersample=1)
    write_scene(s, tmp_path / "images")
    images = list_images(tmp_path / "images")
    pairs = exhaustive_pairs(len(images))
    matcher = OracleMatcher(s, stride=4)
    cache = MatchCache(tmp_path / "out", matcher.describe())
    assert match_pairs_to_cache(images, pairs, matcher, cache)["matched_now"] == 6
    before = {p: cache.get(images[p[0]].name, images[p[1]].name) for p in pairs}
    path = cache.path(images[0].name, images[2].name)
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 10)
    cache = MatchCache(tmp_path / "out", matcher.describe())
    stats = match_pairs_to_cache(images, pairs, matcher, cache)
    assert stats["matched_now"] == 1 and stats["cached_before"] == 5
    for p, (k0, k1, c) in before.items():
        got = cache.get(images[p[0]].name, images[p[1]].name)
        for a, b in zip(got, (k0, k1, c)):
            np.testing.assert_array_equal(a, b)


def _fake_state(step, shape=(3,)):
    import jax.numpy as jnp

    return {"step": jnp.int32(step), "params": {"w": jnp.full(shape, float(step), jnp.float32)},
            "opt_state": {"m": jnp.zeros(shape, jnp.float32)}, "batch_stats": {}, "frozen": {}}  # fmt: skip


def test_unreadable_committed_step_is_moved_aside(tmp_path):
    import glob

    from spider_jax.train.resume import restore_latest_intact

    mgr = trainer.checkpoint_manager(str(tmp_path), keep=3)
    for step in (2, 4):
        trainer.save_train_state(mgr, _fake_state(step), {"iterator": {"n": step}, "pipeline": "p"})
    mgr.close()
    step4 = tmp_path / "checkpoints" / "4"
    for f in glob.glob(str(step4 / "state" / "**" / "d" / "*"), recursive=True):
        with open(f, "r+b") as fh:
            fh.truncate(os.path.getsize(f) // 2)  # committed, then data lost (not what a SIGKILL does)

    mgr = trainer.checkpoint_manager(str(tmp_path), keep=3)
    with pytest.raises(ValueError, match="checkpoint 2 was written by a different input pipeline"):
        restore_latest_intact(mgr, _fake_state(0), "other")  # the pipeline check still runs (on step 2)
    mgr = trainer.checkpoint_manager(str(tmp_path), keep=3)
    with pytest.raises((ValueError, OSError, TypeError)):  # another config: every step fails, none moved
        restore_latest_intact(mgr, _fake_state(0, shape=(5,)), "p")
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["2", "4.unreadable"]  # moved by the 1st call
    mgr = trainer.checkpoint_manager(str(tmp_path), keep=3)
    state, iterator = restore_latest_intact(mgr, _fake_state(0), "p")
    assert int(state["step"]) == 2 and iterator == {"n": 2}
    np.testing.assert_array_equal(state["params"]["w"], np.full(3, 2.0))
    trainer.save_train_state(mgr, _fake_state(4), {"iterator": {"n": 4}, "pipeline": "p"})  # 4 again
    assert mgr.latest_step() == 4
    mgr.close()
