"""The fixtures' deterministic weight rule, with numpy only (see ``tests/data/micro.json`` → ``weight_rule``).

Every state_dict key ``k`` of shape ``S`` draws from its own generator
``numpy.random.default_rng(zlib.crc32(k.encode('utf-8')))`` in float64, then casts to float32.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterator, Mapping, Sequence

import numpy as np


def rule_array(key: str, shape: Sequence[int], kind: str) -> np.ndarray:
    """The value of one state_dict entry under the rule; ``kind`` as in the fixture's ``kinds`` table."""
    s = tuple(shape)
    rng = np.random.default_rng(zlib.crc32(key.encode("utf-8")))
    if kind == "linear_w":
        x = rng.standard_normal(s) / math.sqrt(s[1])
    elif kind == "conv_w":
        x = rng.standard_normal(s) * math.sqrt(2 / (s[1] * s[2] * s[3]))
    elif kind in ("bias", "norm_b"):
        x = rng.standard_normal(s) * 0.02
    elif kind == "norm_w":
        x = 1 + 0.1 * rng.standard_normal(s)
    elif kind == "bn_mean":
        x = rng.standard_normal(s) * 0.05
    elif kind == "bn_var":
        x = rng.uniform(0.5, 1.5, s)
    elif kind == "bn_count":
        return np.zeros(s, np.int64)
    elif kind == "param":
        x = rng.standard_normal(s) * 0.02
    else:
        raise ValueError(f"{key}: unknown weight-rule kind {kind!r}")
    return x.astype(np.float32)


def rule_state_dict(manifest: Mapping[str, Sequence], kinds: Mapping[str, str]) -> Iterator:
    """Yield ``(key, array)`` for every ``manifest`` entry (``key -> [shape, dtype]``), lazily."""
    for key, (shape, _dtype) in manifest.items():
        if key not in kinds:
            raise KeyError(f"fixture has no weight-rule kind for {key!r}")
        yield key, rule_array(key, shape, kinds[key])
