"""Calibration's failure paths: no temporary database is left behind when a later stage fails."""

from __future__ import annotations

import os

import pytest

try:
    import pycolmap
except ImportError:
    pycolmap = None

pytestmark = pytest.mark.skipif(pycolmap is None, reason="pycolmap is not installed (pip install -e '.[sfm]')")


def _leftovers(out) -> list[str]:
    return [f for f in os.listdir(out) if ".tmp" in f] if os.path.isdir(out) else []


@pytest.fixture(scope="module")
def scene12(tmp_path_factory):
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    root = tmp_path_factory.mktemp("scene12")
    s = make_multiview_scene(12, H=96, W=128, seed=0)
    write_scene(s, root / "images", root / "gt")
    return s, root


def test_failing_later_stage_leaves_no_temporary_database(scene12, tmp_path, monkeypatch):
    """A database write or the verification that raises (an error, an interrupt) removes ``database.db.tmp*``."""
    from spider_jax.sfm import database as dbm
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12

    def fail(*args, **kw):
        raise KeyboardInterrupt

    out = tmp_path / "out"
    for stage in ("write_features", "verify"):
        with monkeypatch.context() as m:
            m.setattr(dbm, stage, fail)
            with pytest.raises(KeyboardInterrupt):
                calibrate(root / "images", out, OracleMatcher(s, keep=0.01), camera_model="PINHOLE",
                          pairs="sequential:1", progress=False)  # fmt: skip
        assert _leftovers(out) == [], stage
