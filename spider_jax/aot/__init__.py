"""Compile a train step or the inference pass ahead of time, without running it, and report its memory.

    python -m spider_jax.aot --program train --config warp_head --size 384x512 --batch 32 --target tpu:v5e:2x4
    python -m spider_jax.aot --program infer --config warp_head --batch 4 --target tpu:v5e:2x2 --devices 1
    python -m spider_jax.aot --program train --config warp_head_tiny --size 64x64 --batch 8 --target cpu --cpu-devices 8

prints one JSON object: the per-device bytes XLA plans for (``argument``, ``temp``, ``output``, ``alias``
and ``total = argument + output - alias + temp``, from ``compiled.memory_analysis()``), the chip's HBM
(:data:`HBM_BYTES`), ``fits`` and ``headroom``, XLA's ``flops`` / ``bytes_accessed`` estimates
(``cost_analysis()``; on TPU they undercount convolutions, do not use them for MFU), the count of each
collective in the optimised HLO (:func:`count_collectives`; static counts: one inside the scanned
ViT/decoder blocks runs once per block), ``compile_s`` and the settings used.

Targets:

* ``tpu:<topology>`` (``tpu:v5e:2x4``, ``tpu:v4:2x2x1``, ``tpu:v5p:2x2x1``, ``tpu:v6e:2x2``): a *deviceless*
  compile for that TPU slice on this (CPU) host. Needs ``libtpu`` (``pip install -e ".[tpu]"``, pinned to
  the jax pin); no TPU is attached. Topology names must cover whole hosts (``v5e:2x2`` is the smallest
  v5e one); ``--devices N`` compiles for the first ``N`` chips of it (e.g. one chip). v4 and v5p are laid
  out as megacore chips (one device per chip), as TPU VMs run them.
* ``cpu`` (``--cpu-devices N`` fakes ``N`` host devices: the tests' 8-device meshes), ``gpu`` (the GPUs
  attached to this host).

``--program train``: :func:`spider_jax.train.step.make_train_step` of ``--config``, its state sharded by
:func:`spider_jax.train.sharding.state_shardings` over ``--mesh`` (``DATAxFSDP``, as ``train.py``) and
donated, ``--batch`` global pairs (run in both orders: ``2 x batch`` ordered pairs in the step) split over
every device. ``--program infer``: the matcher's 512 pass in both orders (``spider_jax.inference.low_pass``:
dense warps, descriptors) on ``--batch`` pairs split over a 1-D ``'data'`` mesh, the weights
replicated; ``infer-high`` its ``res='high'`` warp refinement at ``--size`` (e.g. 1200x1600, seeded by
the 512 pass's outputs) and ``infer-crops`` the descriptor heads on ``--batch`` crop pairs of ``--size``
(384x512), the two other passes of ``res='high'``. Nothing is allocated: the model, state and batch
are abstract (``jax.eval_shape``).

``--precision`` / ``--remat``: the training policy (``TrainConfig.precision`` / ``.remat``; for
``infer`` ``spider_jax.models.policy.apply_policy``). Defaults: the config's own settings.

Modules: :mod:`~spider_jax.aot.analysis` (read-outs of a compiled program: collectives, memory, cost, the TPU
compiler's out-of-memory message, the HBM table), :mod:`~spider_jax.aot.lowering` (target devices, abstract
batches, the lowered train step and inference passes, :func:`~spider_jax.aot.lowering.compile_program`) and
``__main__`` (the command line). Importing this package imports no jax.
"""
