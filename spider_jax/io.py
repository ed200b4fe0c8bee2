"""Files: safe readers of the files people give us and atomic writers of the files we leave behind.

Writers here never leave a half-written file under the final name: they write a temporary file in the
same folder, flush it to disk, then ``os.replace`` it (atomic on POSIX), so a run killed mid-write leaves
the previous version or nothing. (The readers of distributed benchmark files join this module in #20.)
"""

from __future__ import annotations

import json
import os
import shutil
from typing import Any


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary name, fsync, ``os.replace``)."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path, obj: Any, *, default=float) -> None:
    """``obj`` as indented JSON (``default`` converts what JSON lacks, numpy scalars by default)."""
    atomic_write_text(path, json.dumps(obj, indent=1, default=default) + "\n")


def replace_dir(tmp_dir, final_dir) -> None:
    """Move the finished ``tmp_dir`` to ``final_dir``, replacing what was there (never a mix of both)."""
    old = None
    if os.path.exists(final_dir):
        old = f"{final_dir}.old{os.getpid()}"
        os.replace(final_dir, old)
    os.replace(tmp_dir, final_dir)
    if old:
        shutil.rmtree(old, ignore_errors=True)
