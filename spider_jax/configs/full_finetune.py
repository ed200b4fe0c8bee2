"""Whole-model fine-tune, released architecture: the warp head, its VGG19-BN and the Aerial-MASt3R encoder and
decoders all trained, the backbone at a tenth of the head's learning rate.

Command (converted weights from ``convert_weights.py``; dataset roots in dust3r's preprocessed layout)::

    python train.py --config full_finetune --workdir runs/full_finetune --mesh 1x16 \
        init=/ckpt/aerial_mast3r init_vgg=/ckpt/vgg19_bn_imagenet \
        data.sources.0.root=/data/megadepth_processed data.sources.1.root=/data/aerial_megadepth_processed

``warp_head``'s data, schedule and head settings; heads at 1e-4, the VGG trunk at lr / 20 (RoMa), encoder and
decoders at lr / 10 (``encoder_lr_mult``, ``decoder_lr_mult``; ``optim.layer_decay`` is off). Every matmul /
convolution in bfloat16 with float32 master weights, the warp head, the VGG layers and every scanned ViT block
rematerialised (``remat='all'``), ``grad_accum=2`` micro-batches of 16 (one pair per chip of a v5e-16).
Parameters, gradients and Adam moments are FSDP-split over the mesh's ``'fsdp'`` axis: give ``--mesh 1xN``
(``--mesh auto`` is data parallel only and replicates them; docs/SCALING.md, "Whole-model fine-tune", for the
slices it fits). Expected result (compiled ahead of time, not run: no accelerator was available):
``python -m spider_jax.aot --program train --config full_finetune --target tpu:v5e:4x4 --mesh 1x16 --size
384x512 --batch 32`` fits at 11.65 GiB per v5e chip (27 % headroom).
"""

import dataclasses

from spider_jax.configs import warp_head
from spider_jax.train.config import TrainConfig


def get_config() -> TrainConfig:
    base = warp_head.get_config()
    optim = dataclasses.replace(base.optim, encoder_lr_mult=0.1, decoder_lr_mult=0.1)
    return dataclasses.replace(base, optim=optim, train_backbone=("encoder", "decoder"), remat="all", grad_accum=2)
