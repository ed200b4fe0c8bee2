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

log = logging.getLogger(__name__)


def restore_latest_intact(mgr, state: dict, pipeline: str, same: tuple[str, ...] = ()):
    """:func:`spider_jax.train.trainer.restore_latest`, skipping unreadable newest steps (see above)."""
    from spider_jax.train.trainer import restore_latest, restore_state

    steps = sorted(mgr.all_steps(), reverse=True)
    first_error = None
    for k, step in enumerate(steps):
        try:
            restore_state(mgr, state, step)
        except Exception as e:  # orbax's errors while reading are of many types (ValueError, OSError, ...)
            first_error = first_error or e
            log.warning("checkpoint %d cannot be restored (%s: %s)", step, type(e).__name__, str(e)[:200])
            continue
        if k:
            if jax.process_index() == 0:
                for bad in steps[:k]:
                    path = os.path.join(str(mgr.directory), str(bad))
                    os.replace(path, f"{path}.unreadable")
                    log.warning("checkpoint %d moved aside to %s.unreadable; resuming from %d", bad, path, step)
            from spider_jax import distributed

            distributed.barrier()
            mgr.reload()
        return restore_latest(mgr, state, pipeline, same)
    if first_error is not None:
        raise first_error
    return state, None
