"""Subprocess worker of tests/test_eval_distributed.py (it needs fake CPU devices, set before JAX starts).

python tests/workers/eval_worker.py mesh OUT.npz   # 4 fake devices: match_batch with and without a data mesh
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np

from spider_jax.data.synthetic import make_pair
from spider_jax.fixtures import fixture_matcher
from spider_jax.mesh import data_mesh

DATA = Path(__file__).parents[1] / "data"
FIELDS = ("warp_0to1", "certainty_0to1", "warp_1to0", "certainty_1to0", "desc0", "desc_conf1")


def mesh(out: str) -> None:
    assert jax.local_device_count() == 4, jax.devices()
    meta = json.loads((DATA / "micro.json").read_text())
    pairs = [make_pair(i, H=96, W=128) for i in range(3)]  # 3 pairs on 4 devices: one padded slot
    images0, images1 = [p["image0"] for p in pairs], [p["image1"] for p in pairs]
    results = {}
    for name, m in (("single", None), ("mesh", data_mesh())):
        matcher = fixture_matcher(meta, coarse_size=64, fine_size=128, mesh=m)
        dense = matcher.match_batch(images0, images1)
        for i, r in enumerate(dense):
            for f in FIELDS:
                results[f"{name}/{i}/{f}"] = np.asarray(getattr(r, f))
            kp = matcher.match_keypoints(r, jax.random.key(i), num=500)
            results[f"{name}/{i}/kpts0"], results[f"{name}/{i}/kpts1"] = kp.kpts0, kp.kpts1
        if m is not None:  # the weights really are on every device
            leaf = jax.tree.leaves(matcher.model.backbone)[0]
            results["weight_devices"] = np.array(len(leaf.sharding.device_set))
    np.savez(out, **results)


if __name__ == "__main__":
    {"mesh": mesh}[sys.argv[1]](*sys.argv[2:])
