"""Warp head, paper settings: RoMa-style warp head + its VGG19-BN on a frozen Aerial-MASt3R.

Command (converted weights from ``convert_weights.py``; dataset roots in dust3r's preprocessed layout)::

    python train.py --config warp_head --workdir runs/warp_head \
        init=/ckpt/aerial_mast3r init_vgg=/ckpt/vgg19_bn_imagenet \
        data.sources.0.root=/data/megadepth_processed data.sources.1.root=/data/aerial_megadepth_processed

Paper: 160 epochs x 40 K pairs, AdamW 1e-4, linear warm-up then cosine, max side 512, 4 x H200; the batch
size is not stated. Here: batch 32 (per process), 200 K steps = 6.4 M pairs, warm-up 5 % (croco's 40 of
800 epochs); the VGG trunk at lr / 20 (RoMa); every matmul / convolution in bfloat16, the warp head's
blocks rematerialised (``remat='heads'``); each batch runs as ``grad_accum=4`` micro-batches of 8, one
optimizer update per batch. On other device counts keep ``data.batch_size`` a multiple of
``grad_accum x devices`` (memory per chip and how to choose ``grad_accum``: docs/SCALING.md, "Configs").
Expected result: the released checkpoint's warp quality (``eval.py``'s benchmarks; not measured: no
accelerator was available).
"""

from spider_jax.config import SpiderConfig
from spider_jax.data.pipeline import DataConfig, SourceConfig
from spider_jax.train.config import OptimConfig, TrainConfig

STEPS = 160 * 40_000 // 32


def get_config() -> TrainConfig:
    data = DataConfig(
        sources=(
            SourceConfig("megadepth", weight=0.5, index="all_metadata.npz"),
            SourceConfig("megadepth", weight=0.5, index="aerial_megadepth_train_part1.npz"),
        ),
        batch_size=32,
        p_portrait=0.25,
        num_threads=16,
        prefetch=8,
    )
    return TrainConfig(
        head="warp",
        model=SpiderConfig(),
        data=data,
        eval_source=SourceConfig("synthetic", length=16, seed=1000),
        optim=OptimConfig(lr=1e-4, warmup_steps=STEPS // 20),
        steps=STEPS,
        train_fine_encoder=True,
        precision="bfloat16",
        remat="heads",
        grad_accum=4,
        log_every=100,
        ckpt_every=5000,
        eval_every=5000,
    )
