"""Two-view benchmarks (``spider/benchmarks.py``, ``eval_relpose.py``): one module per benchmark
(``megadepth``, ``scannet``, ``aerial``, ``zeb``, ``homography``) with its file ``LAYOUT`` and ``load_pairs``;
shared matchers, pose loop and outputs in ``common``; safe readers of the distributed file formats in
``files``; robust estimators in ``estimators``; the paper's results table in ``report``. The command line
is ``eval.py`` at the repository root."""

from __future__ import annotations

from spider_jax.api import SpiderMatcher
from spider_jax.config import load_model_config
from spider_jax.eval import aerial, homography, megadepth, scannet, zeb
from spider_jax.eval.common import SiftPairMatcher, SpiderPairMatcher, run_pose

BENCHMARKS = {
    "megadepth1500": megadepth,
    "scannet1500": scannet,
    "aerialmega": aerial,
    "zeb": zeb,
    "hpatches": homography,
}


def make_matcher(name="spider", weights=None, random_weights=False, config=None, res="low", **spider_kw):
    """The benchmark matcher. SPIDER needs ``weights`` (a converted checkpoint) unless ``random_weights``
    is set explicitly (smoke tests only; ``config`` then picks the architecture, default the released one).

    Args:
      spider_kw: ``bn_mode``, ``coarse_size``, ``fine_size``, ``mesh``, ``crops`` (:class:`SpiderMatcher`),
        ``num``, ``ensemble``.
    Raises:
      ValueError: a refused or contradictory combination, with the reason.
    """
    if name == "sift":
        return SiftPairMatcher()
    if name != "spider":
        raise ValueError(f"unknown matcher {name!r}; use 'spider' or 'sift'")
    if weights and random_weights:
        raise ValueError("--weights and --random-weights exclude each other")
    if config and not random_weights:
        raise ValueError("--config only applies with --random-weights (a checkpoint defines its own architecture)")
    if not weights and not random_weights:
        raise ValueError(
            "--matcher spider needs --weights DIR (a converted checkpoint): random weights are not a matcher. "
            "Use --matcher sift for a baseline without weights, or --random-weights for a smoke test."
        )
    num, ensemble = spider_kw.pop("num", 5000), spider_kw.pop("ensemble", "concat")
    if weights:
        matcher = SpiderMatcher.from_pretrained(weights, **spider_kw)
    else:
        matcher = SpiderMatcher.from_config(load_model_config(config) if config else None, seed=0, **spider_kw)
    return SpiderPairMatcher(matcher, res=res, num=num, ensemble=ensemble)


def run_benchmark(bench: str, pairs, matcher, **kw):
    """``(summary, rows)`` of ``pairs`` (from ``BENCHMARKS[bench].load_pairs``): pose (per dataset and
    their mean for ZEB) or homography protocol. ``estimator``: a name or an ``Estimator``."""
    run = {"hpatches": homography.run_homography, "zeb": zeb.run_zeb}.get(bench, run_pose)
    return run(pairs, matcher, label=bench, **kw)
