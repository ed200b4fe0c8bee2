"""Warp head, tiny: the micro widths (1.2 M parameters) on synthetic ray-cast scenes at 48x64 (HxW), on a CPU.

Command::

    python train.py --config warp_head_tiny --workdir runs/warp_head_tiny [--steps N]

Random backbone and VGG (no converted weights needed); the VGG trunk trains at the head's learning rate;
200 training scenes, 16 held-out ones (seed 1000). ``tests/test_train.py`` runs it for 24 steps.

Expected time: ~9 min on 2 shared CPU cores (one compile of ~1 min, then ~0.17 s per step of 2 pairs).
Expected result (measured, 3000 steps; held-out pairs, BatchNorm 'official'): EPE 21.8 px -> 6.1 px at
step 1000 (best) -> 7.1 px at 3000; PCK@1/3/5 px 0.001/0.009/0.034 -> 0.037/0.258/0.508 (step 1000) ->
0.027/0.186/0.383. Training pairs reach EPE 4.1 px, PCK@3 0.49: 200 scenes are too few, it overfits
after ~1000 steps. The loss falls from 7.3 to 3.4 (train) and 7.3 -> 5.8 (held out, step 1000).

Real pair (``bench/real_pair_eval.py --workdir DIR``: Middlebury motorcycle, GT from its disparity, at
48x64): EPE 24.7 px at initialisation -> 6.2 / 4.2 / 7.3 px at steps 2000 / 2500 / 3000, PCK@5 0.05 ->
0.38 / 0.60 / 0.25. The trained model moves far towards the truth but does **not** beat the identity warp
(EPE 2.95 px, PCK@5 0.99: at 64 px wide the disparities are only a few pixels); at 96x128, a size it
never saw, it fails (EPE ~33 px vs 5.9 for the identity).

Trained at 96x128 instead (17 min on 2 cores, ~0.5 s per step)::

    python train.py --config warp_head_tiny --workdir runs/tiny128 --steps 2000 "data.sources.0.render_hw=(144,192)" \
        "data.resolutions=((96,128),)" "eval_source.render_hw=(144,192)" "eval_size=(96,128)" data.sources.0.length=400

held-out synthetic EPE 44.7 px -> 10.4 / 9.1 / 9.7 / 9.1 px at steps 500 / 1000 / 1500 / 2000 (PCK@3 0.003 ->
0.32), and on the real motorcycle pair at 96x128 EPE 47.9 px -> 14.6 / 6.1 / **3.8** / 4.7 px, PCK@3 0.0004 ->
0.02 / 0.29 / **0.68** / 0.48, PCK@5 0.001 -> 0.83 (step 1500): this one beats the identity warp (EPE 5.9 px,
PCK@3 0.18, PCK@5 0.44) — trained on synthetic scenes only, it matches a real stereo pair better than
"no motion". Still a toy (1.2 M parameters, random backbone), not a stereo matcher.
"""

from spider_jax.config import TINY_MODEL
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
        model=TINY_MODEL,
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
