"""The training configs that ship with the package: one module per config, each with ``get_config()``, and
their look-up, :func:`load` / :func:`names`.

``train.py --config NAME`` (and ``python -m spider_jax.aot --config NAME``) takes a module name of this package
(:func:`names`: ``warp_head``, ``desc_head``, ``warp_head_tiny``, ``desc_head_tiny``, ``full_finetune``,
``full_finetune_tiny``) or a path to any ``.py`` file with a ``get_config()``.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import pkgutil

from spider_jax.train.config import TrainConfig

# Released names that were renamed: the old name raises an error naming the new one.
RENAMED = {"feature_head": "desc_head", "feature_head_tiny": "desc_head_tiny"}


def names() -> list[str]:
    """The configs that ship with the package: the modules of this package."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def load(name_or_path: str) -> TrainConfig:
    """``get_config()`` of the packaged config ``spider_jax.configs.<name>`` (:func:`names`) or of a ``.py``
    path."""
    name = name_or_path
    if name.endswith(".py"):
        if not os.path.isfile(name):
            raise FileNotFoundError(f"no config file {name!r}")
        spec = importlib.util.spec_from_file_location(f"spider_configs.{os.path.basename(name)[:-3]}", name)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    elif name in names():
        module = importlib.import_module(f"{__name__}.{name}")
    elif name in RENAMED:
        raise FileNotFoundError(f"config {name!r} is now called {RENAMED[name]!r} (the descriptor head is 'desc')")
    else:
        raise FileNotFoundError(f"no config {name!r}: give a path to a .py file or one of {', '.join(names())}")
    return module.get_config()
