"""Per-pair match cache on disk: ``OUT/matches/<key>.npz``, written atomically, so that an interrupted
run resumes where it stopped and re-mapping never re-matches.

The cache is bound to the matcher's configuration (``OUT/matches/config.json``): a run with another
matcher or other settings refuses to mix its matches with the cached ones.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from spider_jax.io import atomic_write_json
from spider_jax.sfm import CalibrationError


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

    def path(self, name0: str, name1: str) -> str:
        key = hashlib.sha1(f"{name0}\0{name1}".encode()).hexdigest()[:20]
        return os.path.join(self.dir, f"{key}.npz")

    def has(self, name0: str, name1: str) -> bool:
        return os.path.exists(self.path(name0, name1))

    def put(self, name0: str, name1: str, kpts0, kpts1, conf) -> None:
        path = self.path(name0, name1)
        tmp = f"{path[:-4]}.tmp{os.getpid()}.npz"
        np.savez(
            tmp,
            name0=np.array(name0),
            name1=np.array(name1),
            kpts0=np.asarray(kpts0, np.float32).reshape(-1, 2),
            kpts1=np.asarray(kpts1, np.float32).reshape(-1, 2),
            conf=np.asarray(conf, np.float32).reshape(-1),
        )
        os.replace(tmp, path)

    def get(self, name0: str, name1: str):
        """``(kpts0 [n, 2], kpts1 [n, 2], conf [n])`` of a cached pair."""
        path = self.path(name0, name1)
        try:
            with np.load(path) as f:
                if str(f["name0"]) != name0 or str(f["name1"]) != name1:
                    raise CalibrationError(f"{path}: holds the pair {f['name0']} / {f['name1']}, not {name0} / {name1}")
                return f["kpts0"], f["kpts1"], f["conf"]
        except (OSError, ValueError, KeyError, EOFError) as e:
            raise CalibrationError(f"{path}: unreadable cached matches ({e}); delete it to re-match the pair") from e
