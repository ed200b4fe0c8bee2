"""Mapping through pycolmap 4.2.1: ``incremental_mapping`` (COLMAP's mapper, with its local and global
bundle adjustments) or ``global_mapping`` (GLOMAP: rotation averaging, global positioning, bundle
adjustment), the largest model kept and written atomically as ``sparse/0`` in binary and text.
"""

from __future__ import annotations

import os
import shutil

from spider_jax.io import replace_dir
from spider_jax.sfm import CalibrationError
from spider_jax.sfm.database import require_pycolmap

MAPPERS = ("incremental", "global")


def run_mapper(db_path, image_dir, work_dir, *, mapper="incremental", n_images: int, seed: int = 0,
               num_threads: int = -1, min_num_matches: int = 15):  # fmt: skip
    """Run the mapper into ``work_dir`` (deleted first); returns the reconstruction with most images.

    Raises:
      CalibrationError: no model, or the largest registers fewer than two images.
    """
    pycolmap = require_pycolmap()
    if mapper not in MAPPERS:
        raise CalibrationError(f"--mapper {mapper!r}: use one of {MAPPERS}")
    shutil.rmtree(work_dir, ignore_errors=True)
    os.makedirs(work_dir)
    pycolmap.set_random_seed(seed)
    if mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.min_model_size = min(options.min_model_size, max(2, n_images // 2))
        options.ba_refine_principal_point = False
        fn = pycolmap.incremental_mapping
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.min_model_size = min(options.min_model_size, max(2, n_images // 2))
        fn = pycolmap.global_mapping
    options.random_seed = seed
    options.num_threads = num_threads
    options.min_num_matches = min_num_matches
    models = fn(str(db_path), str(image_dir), str(work_dir), options)
    models = [m for m in models.values() if m.num_reg_images() > 0]
    if not models:
        raise CalibrationError(
            f"the {mapper} mapper built no model from {n_images} images: too few verified matches between them; "
            "try --pairs exhaustive, --matcher spider, or more overlapping images"
        )
    best = max(models, key=lambda m: (m.num_reg_images(), m.num_points3D()))
    if best.num_reg_images() < 2:
        raise CalibrationError(f"the {mapper} mapper registered {best.num_reg_images()} image(s): no calibration")
    return best, len(models)


def write_model(reconstruction, sparse_dir) -> str:
    """``sparse_dir/0`` with the model in COLMAP's binary and text formats, replaced atomically."""
    os.makedirs(sparse_dir, exist_ok=True)
    final = os.path.join(sparse_dir, "0")
    tmp = os.path.join(sparse_dir, f".0.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    reconstruction.write_binary(tmp)
    reconstruction.write_text(tmp)
    replace_dir(tmp, final)
    return final
