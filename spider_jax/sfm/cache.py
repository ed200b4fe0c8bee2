"""Per-pair match cache on disk: ``OUT/matches/<key>.npz``, written atomically, so that an interrupted
run resumes where it stopped and re-mapping never re-matches.

An entry is written to ``<key>.npz.tmp<pid>``, flushed to disk and renamed; a writer killed mid-write
leaves only that temporary (removed by the next run once it is an hour old, and never read). An entry
that is cut short anyway (a file system that lost unflushed data in a crash) is not a valid zip file:
:meth:`MatchCache.has` reports it missing, so the pair is matched again and the entry replaced.

The cache is bound to the matcher's configuration (``OUT/matches/config.json``): a run with another
matcher or other settings refuses to mix its matches with the cached ones. An entry is bound to the
contents of its two images: ``digests`` (the BLAKE2b of each file, :func:`spider_jax.sfm.images.file_digest`)
are stored in it, and an entry whose digests differ from the images' now (an image replaced under the same
name) is missing to :meth:`MatchCache.has`, so exactly the pairs of a changed image are matched again.
Entries written without digests (older caches) are missing to a caller that passes them.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import time
import zipfile

import numpy as np

from spider_jax.io import atomic_write_json, atomic_writer
from spider_jax.sfm import CalibrationError

_FIELDS = {"name0.npy", "name1.npy", "kpts0.npy", "kpts1.npy", "conf.npy"}
STALE_TMP_S = 3600  # a temporary this old belongs to a killed writer (a put takes milliseconds)


class MatchCache:
    def __init__(self, out_dir, config: dict):
        self.dir = os.path.join(out_dir, "matches")
        os.makedirs(self.dir, exist_ok=True)
        self.config = json.loads(json.dumps(config, default=str))
        cfg_path = os.path.join(self.dir, "config.json")
        if os.path.exists(cfg_path):
            with open(cfg_path) as f:
                old = json.load(f)
            if old != self.config:
                raise CalibrationError(
                    f"{cfg_path}: the cached matches were made with another matcher configuration\n"
                    f"  cached: {json.dumps(old, sort_keys=True)}\n"
                    f"  now:    {json.dumps(self.config, sort_keys=True)}\n"
                    "Use another --out directory, or --rematch to delete the cache."
                )
        else:
            atomic_write_json(cfg_path, self.config)
        self._remove_stale_temporaries()

    @staticmethod
    def clear(out_dir) -> int:
        """Delete the cache of ``out_dir`` (``--rematch``): its entries, temporaries and ``config.json``; any
        other file in ``matches/`` is left. Returns the number of files deleted."""
        folder = os.path.join(out_dir, "matches")
        mine = [os.path.join(folder, "config.json"), *glob.glob(os.path.join(folder, "*.npz"))]
        mine += glob.glob(os.path.join(folder, "*.tmp*"))
        n = 0
        for path in mine:
            with contextlib.suppress(FileNotFoundError):
                os.remove(path)
                n += 1
        return n

    def _remove_stale_temporaries(self) -> None:
        now = time.time()
        for tmp in glob.glob(os.path.join(self.dir, "*.tmp*")):
            try:
                if now - os.path.getmtime(tmp) > STALE_TMP_S:
                    os.remove(tmp)
            except OSError:  # another process removed it first
                pass

    def path(self, name0: str, name1: str) -> str:
        key = hashlib.sha1(f"{name0}\0{name1}".encode()).hexdigest()[:20]
        return os.path.join(self.dir, f"{key}.npz")

    def has(self, name0: str, name1: str, digests: tuple[str, str] | None = None) -> bool:
        """Whether the pair has a complete entry (a zip with every field: one cut short has no central
        directory, so this reads only the end of the file) made from images with these ``digests``
        (``None``: any)."""
        try:
            with zipfile.ZipFile(self.path(name0, name1)) as z:
                if not _FIELDS <= set(z.namelist()):
                    return False
            return digests is None or _stored_digests(self.path(name0, name1)) == tuple(digests)
        except (OSError, zipfile.BadZipFile, ValueError, KeyError, EOFError):
            return False

    def put(self, name0: str, name1: str, kpts0, kpts1, conf, digests: tuple[str, str] | None = None) -> None:
        """Write the pair's entry; ``digests``: the two images' (stored, checked by :meth:`has`)."""
        path = self.path(name0, name1)
        extra = {"digest0": np.array(digests[0]), "digest1": np.array(digests[1])} if digests else {}
        with atomic_writer(path) as f:
            np.savez(
                f,
                name0=np.array(name0),
                name1=np.array(name1),
                kpts0=np.asarray(kpts0, np.float32).reshape(-1, 2),
                kpts1=np.asarray(kpts1, np.float32).reshape(-1, 2),
                conf=np.asarray(conf, np.float32).reshape(-1),
                **extra,
            )

    def get(self, name0: str, name1: str, digests: tuple[str, str] | None = None):
        """``(kpts0 [n, 2], kpts1 [n, 2], conf [n])`` of a cached pair (made from images with these
        ``digests``, when given: another entry is an error, as the stage before checked :meth:`has`)."""
        path = self.path(name0, name1)
        try:
            with np.load(path) as f:
                if str(f["name0"]) != name0 or str(f["name1"]) != name1:
                    raise CalibrationError(f"{path}: holds the pair {f['name0']} / {f['name1']}, not {name0} / {name1}")
                if digests is not None and _stored_digests(path) != tuple(digests):
                    raise CalibrationError(f"{path}: made from other contents of {name0} / {name1} (an image changed "
                                           "during the run?); run again to re-match the pair")  # fmt: skip
                return f["kpts0"], f["kpts1"], f["conf"]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            raise CalibrationError(f"{path}: unreadable cached matches ({e}); delete it to re-match the pair") from e


def _stored_digests(path) -> tuple[str, str] | None:
    """The image digests stored in an entry (``None``: an entry written without them)."""
    with np.load(path) as f:
        if "digest0" not in f.files:
            return None
        return str(f["digest0"]), str(f["digest1"])
