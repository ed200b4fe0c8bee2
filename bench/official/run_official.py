"""CPU benchmark of the OFFICIAL PyTorch SPIDER symmetric inference (full released SPIDER_two, random weights).

    $DEST/venv/bin/python bench/official/run_official.py [--size 384x512] [--runs 3] [--threads 2]
        [--bn official|eval] [--manifest PATH] [--device cpu|cuda] [--autocast official|off|bf16] [--tf32]
        [--out FILE]

``--device cuda`` (bench/gpu/run.sh) runs it on the GPU, timing with ``torch.cuda.synchronize()`` and
reporting ``torch.cuda.max_memory_allocated()``; there the official heads run under the code's own
``torch.cuda.amp.autocast(bfloat16)`` (``--autocast official``), ``--autocast off`` disables that (all
float32) and ``--autocast bf16`` wraps the whole call in it (all bfloat16). ``--tf32`` allows TF32 matmuls
(``torch.backends.cuda.matmul.allow_tf32``, off by default in torch; cuDNN convolutions use TF32 unless
``torch.backends.cudnn.allow_tf32`` is off). The default (CPU) run is unchanged.

It runs the official code (not part of this repository), which bench/official/setup.sh extracts to
${OFFICIAL_SRC:-$DEST/src}, DEST defaulting to <repo>/.cache/official_bench.

What is timed: `spider.inference.two_symmetric_inference(model, view1, view2, 'cpu')`, the call that the
official evaluation (`spider.benchmarks.spider_two_match_path`, coarse = fine = 512) makes for one pair:
encoder + both VGG trunks once for both images, then decoders + warp head + both descriptor heads in
order (1,2) and in order (2,1), under @torch.inference_mode. Its `torch.cuda.amp.autocast(bf16)` context
is a no-op for CPU tensors, so everything runs in float32. The matching post-processing
(fast reciprocal NN, match/sample_symmetric) is not timed (spider_jax.bench does not time it either).

One warm-up run (reported as first_run_s) is excluded; then --runs timed runs. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(HERE, "shims"))
# The key/shape manifest of the released checkpoint, in the shared fixtures next to the repo (if present).
DEFAULT_MANIFEST = os.path.join(os.path.dirname(REPO), "shared", "fixtures", "manifest_spider_two_full.json")

# The constructor string of the released SPIDER_two (manifests_summary.json, spider_two.config), with
# load_model's inference replacements already applied (PatchEmbedDust3R, landscape_only=False).
# vgg_pretrained=False: no ImageNet download (weights are random anyway).
CONFIG = (
    "SPIDER_two(enc_depth=24, dec_depth=12, enc_embed_dim=1024, dec_embed_dim=768, enc_num_heads=16, "
    "dec_num_heads=12, pos_embed='RoPE100', patch_embed_cls='PatchEmbedDust3R', img_size=(512, 512), "
    "head_type1='warp', head_type2='msfr', freeze='backbone', local_feat_dim=24, desc_mode='norm', "
    "desc_conf_mode=('exp', 0, inf), vgg_pretrained=False, landscape_only=False)"
)


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="384x512", help="HxW of both images (multiples of 16)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--bn",
        choices=("official", "eval"),
        default="official",
        help="official: the model as load_model returns it (no .eval(): BatchNorm uses batch statistics, "
        "as the released evaluation does); eval: model.eval() (running statistics)",
    )
    ap.add_argument(
        "--manifest",
        default=DEFAULT_MANIFEST,
        help="key/shape manifest to check the state_dict against ('' to skip; skipped when the file is absent; "
        "default ../shared/fixtures/manifest_spider_two_full.json next to the repo)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument(
        "--autocast",
        choices=("official", "off", "bf16"),
        default="official",
        help="CUDA only: official = the code's own bf16 autocast of the heads; off = all float32; bf16 = all bf16",
    )
    ap.add_argument("--tf32", action="store_true", help="CUDA: allow TF32 matmuls (torch's default is off)")
    ap.add_argument("--out", help="also append the JSON line to this file")
    return ap.parse_args(argv)


def set_cuda_options(torch, args) -> None:
    """``--tf32``, and ``--autocast off``: the official inference opens torch.cuda.amp.autocast(enabled=True,
    bf16), which this turns into a disabled autocast."""
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    if args.autocast == "off":
        _autocast = torch.cuda.amp.autocast

        def _no_autocast(*a, **k):
            return _autocast(*a, **{**k, "enabled": False})

        torch.cuda.amp.autocast = _no_autocast


def manifest_fields(model, manifest_path: str) -> dict:
    """The report's manifest fields: whether the state_dict's keys and shapes equal the manifest's (with
    both element counts), or ``None`` and a note saying why it was not checked."""
    import numpy as np

    if not manifest_path:
        return {"manifest_keys_shapes_equal": None, "manifest_note": "skipped (--manifest '')"}
    if not os.path.exists(manifest_path):
        return {"manifest_keys_shapes_equal": None, "manifest_note": f"skipped: {manifest_path} not found"}
    with open(manifest_path) as f:
        manifest = json.load(f)
    got = {k: list(v.shape) for k, v in model.state_dict().items()}
    want = {k: list(v[0]) for k, v in manifest.items()}
    manifest_ok = got == want
    if not manifest_ok:
        missing = sorted(set(want) - set(got))[:5]
        extra = sorted(set(got) - set(want))[:5]
        bad = [k for k in set(got) & set(want) if got[k] != want[k]][:5]
        print(f"manifest mismatch: missing {missing} extra {extra} shape {bad}", file=sys.stderr)
    n_params = sum(p.numel() for p in model.parameters())
    n_buffers = sum(b.numel() for b in model.buffers())
    return {
        "manifest_keys_shapes_equal": manifest_ok,
        "manifest_numel": sum(int(np.prod(want[k])) for k in want),
        "params_plus_buffers": n_params + n_buffers,
    }


def random_views(h: int, w: int, seed: int, img_norm, collate_with_cat):
    """One random image pair, prepared exactly like resize_image_with_intrinsics + collate_with_cat."""
    import numpy as np
    import PIL.Image
    import torch

    rng = np.random.default_rng(seed)
    views = []
    for i in range(2):
        img = PIL.Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        views.append(
            dict(
                img=img_norm(img)[None], true_shape=torch.from_numpy(np.int32([img.size[::-1]])), idx=i, instance=str(i)
            )
        )
    return collate_with_cat([(views[0], views[1])])


def time_runs(infer, runs: int, cuda: bool, whole_bf16: bool):
    """``(first_s, times, finite, shapes)``: the warm-up call of ``infer()`` (its outputs checked for
    finiteness and their shapes recorded), then ``runs`` timed calls; ``whole_bf16`` wraps each call in a
    CUDA bfloat16 autocast."""
    import contextlib

    import torch

    def run():
        whole = torch.autocast("cuda", dtype=torch.bfloat16) if whole_bf16 else None
        t = time.perf_counter()
        with whole or contextlib.nullcontext():
            out = infer()
        if cuda:
            torch.cuda.synchronize()
        dt = time.perf_counter() - t
        return dt, out

    first_s, out = run()
    (c12, c21), res = out
    finite = bool(
        all(torch.isfinite(c[1][k]).all() for c in (c12, c21) for k in ("flow", "certainty"))
        and all(torch.isfinite(r["desc"]).all() for r in res)
    )
    shapes = {"flow12_s1": list(c12[1]["flow"].shape), "desc11": list(res[0]["desc"].shape)}
    del out, c12, c21, res
    times = [run()[0] for _ in range(runs)]
    return first_s, times, finite, shapes


def main(argv=None) -> int:
    args = parse_args(argv)
    h, w = (int(v) for v in args.size.lower().split("x"))
    assert h % 16 == 0 and w % 16 == 0, "size must be multiples of 16"

    import warnings

    warnings.filterwarnings("ignore", category=UserWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)

    import numpy as np
    import official_shims  # noqa: F401  (sys.path + import stubs; see README.md)
    import torch

    torch.set_num_threads(args.threads)
    cuda = args.device == "cuda"
    if cuda:
        set_cuda_options(torch, args)

    # spider.inference first: it puts the vendored dust3r on sys.path (path_to_dust3r)
    from spider.inference import two_symmetric_inference

    # isort: split
    from dust3r.utils.device import collate_with_cat
    from spider.model import SPIDER_two, inf  # noqa: F401  (both are used by eval(CONFIG))
    from spider.utils.image import ImgNorm

    # ---- model: deterministic random init (torch default initialisers under a fixed seed) ----
    t0 = time.perf_counter()
    torch.manual_seed(args.seed)
    model = eval(CONFIG)
    model = model.to(args.device)  # float32 (the default dtype), as load_model(...).to(device)
    if args.bn == "eval":
        model.eval()
    init_s = time.perf_counter() - t0
    n_params = sum(p.numel() for p in model.parameters())
    manifest = manifest_fields(model, args.manifest)

    view1, view2 = random_views(h, w, args.seed, ImgNorm, collate_with_cat)
    infer = lambda: two_symmetric_inference(model, view1, view2, args.device)  # noqa: E731
    first_s, times, finite, shapes = time_runs(infer, args.runs, cuda, cuda and args.autocast == "bf16")

    report = {
        "impl": "official",
        "device": torch.cuda.get_device_name(0) if cuda else "cpu",
        "size": [h, w],
        "threads": args.threads,
        "torch_threads": torch.get_num_threads(),
        "bn": args.bn,
        "init_s": round(init_s, 2),
        "first_run_s": round(first_s, 3),
        "run_s": [round(t, 3) for t in times],
        "median_s": round(statistics.median(times), 3) if times else None,
        "peak_rss_gb": round(peak_rss_gb(), 3),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "params": n_params,
        "params_m": round(n_params / 1e6, 1),
        "outputs_finite": finite,
        "out_shapes": shapes,
    }
    if cuda:
        report.update(
            autocast=args.autocast,
            matmul_allow_tf32=torch.backends.cuda.matmul.allow_tf32,
            cudnn_allow_tf32=torch.backends.cudnn.allow_tf32,
            peak_device_bytes=torch.cuda.max_memory_allocated(),
            pairs_per_s=round(1 / statistics.median(times), 3) if times else None,
        )
    report.update(manifest)
    print(json.dumps(report), flush=True)
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(report) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
