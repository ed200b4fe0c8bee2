"""Descriptor heads, paper settings: two MSFR heads + their VGG19-BN on a frozen
Aerial-MASt3R, MASt3R's confidence-weighted InfoNCE on 8192 correspondences per pair (half negatives).

Command::

    python train.py --config desc_head --workdir runs/desc_head \
        init=/ckpt/aerial_mast3r init_vgg=/ckpt/vgg19_bn_imagenet \
        data.sources.0.root=/data/megadepth_processed data.sources.1.root=/data/aerial_megadepth_processed

Paper: 50 epochs x 400 K pairs, AdamW 1e-4 with warm-up + cosine, 4 x H200, batch not stated. Here: batch
32 (per process), 625 K steps = 20 M pairs, warm-up 5 %, the VGG trunk at lr / 20; bfloat16 matmuls and
convolutions, the heads' blocks rematerialised, each batch as ``grad_accum=2`` micro-batches of 16 (its memory
per chip: docs/SCALING.md, "Configs").
Expected result: the released checkpoint's descriptor matching (not measured: no accelerator was available).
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
        head="desc",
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
