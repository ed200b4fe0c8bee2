"""Two-view benchmarks (``spider/benchmarks.py``, ``eval_relpose.py``): one module per benchmark
(``megadepth``, ``scannet``, ``aerial``, ``zeb``, ``homography``) with its file ``LAYOUT`` and ``load_pairs``;
the shared pose loop and outputs in ``common`` (its files read with the safe readers of :mod:`spider_jax.io`);
the paper's results table in ``report``. The matchers are :mod:`spider_jax.matchers`, the robust
estimators :mod:`spider_jax.geometry.estimators`. The command line is ``eval.py`` at the repository root."""

from __future__ import annotations

from spider_jax.eval import aerial, homography, megadepth, scannet, zeb
from spider_jax.eval.common import run_pose

BENCHMARKS = {
    "megadepth1500": megadepth,
    "scannet1500": scannet,
    "aerialmega": aerial,
    "zeb": zeb,
    "hpatches": homography,
}


def run_benchmark(bench: str, pairs, matcher, **kw):
    """``(summary, rows)`` of ``pairs`` (from ``BENCHMARKS[bench].load_pairs``): pose (per dataset and
    their mean for ZEB) or homography protocol. ``estimator``: a name or an ``Estimator``."""
    run = {"hpatches": homography.run_homography, "zeb": zeb.run_zeb}.get(bench, run_pose)
    return run(pairs, matcher, label=bench, **kw)
