"""Descriptor heads, paper settings: two MSFR heads + their VGG19-BN on a frozen
Aerial-MASt3R, MASt3R's confidence-weighted InfoNCE on 8192 correspondences per pair (half negatives).

Command::

    python train.py --config feature_head --workdir runs/feature_head \
        init=/ckpt/aerial_mast3r init_vgg=/ckpt/vgg19_bn_imagenet \
        data.sources.0.root=/data/megadepth_processed data.sources.1.root=/data/aerial_megadepth_processed

Paper: 50 epochs x 400 K pairs, AdamW 1e-4 with warm-up + cosine, 4 x H200, batch not stated. Here: batch
32 (per process), 625 K steps = 20 M pairs, warm-up 5 %, the VGG trunk at lr / 20; bfloat16 matmuls and
convolutions, the heads' blocks rematerialised, each batch as ``grad_accum=2`` micro-batches of 16. Memory
(``python -m spider_jax.aot --program train --config feature_head --size 384x512 --batch 32 --target
tpu:v5e:2x4``, docs/SCALING.md): 12.94 GiB per v5e chip (2.65 arguments + 10.28 temporaries), 19 %
headroom on a v5e-8 slice; without accumulation 14.45 GiB, 9.7 % headroom.
Expected time: not measured (no accelerator was available). Expected result: the released checkpoint's
descriptor matching.
"""

from spider_jax.config import SpiderConfig
from spider_jax.data.pipeline import DataConfig, SourceConfig
from spider_jax.train.config import OptimConfig, TrainConfig

STEPS = 50 * 400_000 // 32


def get_config() -> TrainConfig:
    data = DataConfig(
        sources=(
            SourceConfig("megadepth", weight=0.5, index="all_metadata.npz"),
            SourceConfig("megadepth", weight=0.5, index="aerial_megadepth_train_part1.npz"),
        ),
        batch_size=32,
        p_portrait=0.25,
        n_corres=8192,
        num_threads=16,
        prefetch=8,
    )
    return TrainConfig(
        head="feature",
        model=SpiderConfig(),
        data=data,
        eval_source=SourceConfig("synthetic", length=16, seed=1000),
        optim=OptimConfig(lr=1e-4, warmup_steps=STEPS // 20),
        steps=STEPS,
        train_fine_encoder=True,
        precision="bfloat16",
        remat="heads",
        grad_accum=2,
        log_every=100,
        ckpt_every=5000,
        eval_every=5000,
    )
