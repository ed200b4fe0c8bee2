"""Warp head, tiny: the micro widths (1.2 M parameters) on synthetic ray-cast scenes at 48x64 (HxW), on a CPU.

Command::

    python train.py --config warp_head_tiny --workdir runs/warp_head_tiny [--steps N]

Random backbone and VGG (no converted weights needed); the VGG trunk trains at the head's learning rate;
200 training scenes, 16 held-out ones (seed 1000). ``tests/test_train.py`` runs it for 24 steps.
Expected result (3000 steps): held-out EPE 21.8 px -> ~6 px (best at step 1000); the curves, timings, the real
pair and the 96x128 run are in docs/SCALING.md, "Configs".
"""

from spider_jax.config import MICRO_MODEL
from spider_jax.data.pipeline import DataConfig, SourceConfig
from spider_jax.train.config import OptimConfig, TrainConfig


def get_config() -> TrainConfig:
    data = DataConfig(
        sources=(SourceConfig("synthetic", length=200, render_hw=(72, 96), cache=True),),
        batch_size=2,
        resolutions=((48, 64),),
        p_portrait=0.0,
        jitter=(0.2, 0.2, 0.2, 0.05),
        num_threads=1,
        prefetch=2,
    )
    return TrainConfig(
        head="warp",
        model=MICRO_MODEL,
        data=data,
        eval_source=SourceConfig("synthetic", length=16, seed=1000, render_hw=(72, 96), cache=True),
        optim=OptimConfig(lr=1e-3, warmup_steps=100, fine_lr_mult=1.0),
        steps=3000,
        log_every=50,
        ckpt_every=500,
        eval_every=500,
        eval_pairs=16,
        eval_size=(48, 64),
    )
