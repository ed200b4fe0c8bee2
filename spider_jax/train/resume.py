"""Resume from the newest checkpoint that can be read.

A step killed mid-write needs nothing here: orbax (0.12.13, POSIX) writes ``<step>.orbax-checkpoint-tmp-*``
and renames it when complete, and ``latest_step`` skips such a directory (``tests/test_resume.py``). A
*committed* step can still be unreadable -- a file system that lost unflushed data in a crash, a copy cut
short -- and then orbax's restore raises. :func:`restore_latest_intact` tries the steps newest first;
when an older one restores, the unreadable newer ones are moved aside to ``<step>.unreadable`` (so that
the resumed run can save those step numbers again) and the run resumes from it. When none restores, the
newest step's error is raised and nothing is moved (a checkpoint of another configuration fails every
step: it must not be mistaken for damage).
"""

from __future__ import annotations

import logging
import os

import jax

from spider_jax import distributed
from spider_jax.train.checkpoints import restore_state

log = logging.getLogger(__name__)


def _check_pipeline(step: int, saved: str, pipeline: str, same: tuple[str, ...]) -> None:
    """The checkpoint's pipeline description must be ``pipeline`` or one of ``same`` (other descriptions of
    the same pipeline: :func:`~spider_jax.data.pipeline.describe_before_hw`)."""
    if saved != pipeline and saved not in same:
        raise ValueError(
            f"checkpoint {step} was written by a different input pipeline; resuming would change the data.\n"
            f"  saved:   {saved}\n  current: {pipeline}"
        )


def _move_aside(mgr, bad_steps: list[int], step: int) -> None:
    """Rename the unreadable ``bad_steps`` to ``<step>.unreadable`` (process 0) and reload ``mgr``."""
    if jax.process_index() == 0:
        for bad in bad_steps:
            path = os.path.join(str(mgr.directory), str(bad))
            os.replace(path, f"{path}.unreadable")
            log.warning("checkpoint %d moved aside to %s.unreadable; resuming from %d", bad, path, step)
    distributed.barrier()
    mgr.reload()


def restore_latest_intact(mgr, state: dict, pipeline: str, same: tuple[str, ...] = ()):
    """``(state, iterator_state)`` of the newest checkpoint that restores (each step is read once, state
    and pipeline record together), or ``(state, None)`` when there is none; unreadable newer steps are moved
    aside (see above). The checkpoint's pipeline must be ``pipeline`` or one of ``same``."""
    steps = sorted(mgr.all_steps(), reverse=True)
    first_error = None
    for k, step in enumerate(steps):
        try:
            restored, data = restore_state(mgr, state, step, with_data=True)
        except Exception as e:  # orbax's errors while reading are of many types (ValueError, OSError, ...)
            first_error = first_error or e
            log.warning("checkpoint %d cannot be restored (%s: %s)", step, type(e).__name__, str(e)[:200])
            continue
        if k:
            _move_aside(mgr, steps[:k], step)
        _check_pipeline(step, data["pipeline"], pipeline, same)
        log.info("resumed from checkpoint %d", step)
        return restored, data["iterator"]
    if first_error is not None:
        raise first_error
    return state, None
