"""The training configs that ship with the package: one module per config, each with ``get_config()``.

``train.py --config NAME`` (and :func:`spider_jax.train.config.load_config`) takes a module name of this
package (``warp_head``, ``feature_head``, ``warp_head_tiny``, ``feature_head_tiny``) or a path to any ``.py``
file with a ``get_config()``.
"""
