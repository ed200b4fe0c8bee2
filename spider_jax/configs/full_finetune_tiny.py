"""Whole-model fine-tune, tiny: ``warp_head_tiny`` (the same micro model, seed, data and schedule) with the
backbone's encoder and decoders trained too, at a tenth of the head's learning rate, on a CPU.

Command::

    python train.py --config full_finetune_tiny --workdir runs/full_finetune_tiny [--steps N]

Compare its held-out EPE with ``warp_head_tiny``'s (the frozen random backbone of the same seed).
``tests/test_full_finetune.py`` runs it for a few steps. Expected result (tests/test_full_finetune.py, 24 steps
on two scenes at lr 3e-3): the loss falls by more than 15 % and every backbone part moves.
"""

import dataclasses

from spider_jax.configs import warp_head_tiny
from spider_jax.train.config import TrainConfig


def get_config() -> TrainConfig:
    base = warp_head_tiny.get_config()
    optim = dataclasses.replace(base.optim, encoder_lr_mult=0.1, decoder_lr_mult=0.1)
    return dataclasses.replace(base, optim=optim, train_backbone=("encoder", "decoder"))
