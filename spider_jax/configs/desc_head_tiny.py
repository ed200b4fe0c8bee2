"""Descriptor heads, tiny: the micro widths on synthetic ray-cast scenes at 48x64 (HxW), on a CPU.

Command::

    python train.py --config desc_head_tiny --workdir runs/desc_head_tiny [--steps N]

256 correspondences per pair (half negatives); random backbone and VGG. ``tests/test_train.py`` runs it
for 3 steps (train + held-out evaluation).
Expected result (2000 steps): held-out matching accuracy ~0.40 (chance 1/256); the curve and timings are in
docs/SCALING.md, "Configs".
"""

from spider_jax.config import MICRO_MODEL
from spider_jax.data.pipeline import DataConfig, SourceConfig
from spider_jax.train.config import OptimConfig, TrainConfig


def get_config() -> TrainConfig:
    data = DataConfig(
        sources=(SourceConfig("synthetic", length=64, render_hw=(72, 96), cache=True),),
        batch_size=2,
        resolutions=((48, 64),),
        p_portrait=0.0,
        jitter=(0.2, 0.2, 0.2, 0.05),
        n_corres=256,
        num_threads=1,
        prefetch=2,
    )
    return TrainConfig(
        head="desc",
        model=MICRO_MODEL,
        data=data,
        eval_source=SourceConfig("synthetic", length=8, seed=1000, render_hw=(72, 96), cache=True),
        optim=OptimConfig(lr=1e-3, warmup_steps=10, fine_lr_mult=1.0),
        steps=300,
        log_every=10,
        ckpt_every=100,
        eval_every=100,
        eval_pairs=8,
        eval_size=(48, 64),
    )
