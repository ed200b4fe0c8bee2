"""Dump a parity fixture from the OFFICIAL PyTorch SPIDER code, as ../shared/fixtures/README.md describes.

    $DEST/venv/bin/python bench/official/dump_fixture.py OUT.npz --size1 64x96 --size2 64x80 \
        [--seed1 11 --seed2 12] [--model micro|tiny] [--images-from FIXTURE.npz] [--threads 2] \
        [--res high --fine-size1 128x192 --fine-size2 128x160]

Our own code (not the official one): it runs inside the venv that bench/official/setup.sh builds and
imports the official sources that setup.sh extracted (``${OFFICIAL_SRC:-$DEST/src}``). Nothing of the
official code is written into the fixture but its outputs.

- Model: ``--model tiny`` is the released SPIDER_two module tree with encoder/decoder depth 2/2 (197 M
  params, as ``tiny.npz``); ``--model micro`` (default) the same tree with every width shrunk as
  ``micro.npz``'s ``micro_overrides`` (1.18 M params): the official classes (ConvRefiner, GP, Decoder,
  TransformerDecoder, MultiscaleFeatureRefiner's parts, torchvision's VGG ``make_layers``) built with
  smaller widths. The script checks that its state_dict equals the reference micro manifest
  (``tests/data/micro.json``) key for key and shape for shape.
- Weights: the fixture weight rule (README "The weight rule"), one numpy generator per key; the
  ``kinds`` come from the module types (Linear, Conv2d, LayerNorm/BatchNorm, other parameters).
- Images: uint8 RGB from ``numpy.random.default_rng(seed)`` (smoothed noise), or the ``input/img*_uint8``
  of an existing fixture (``--images-from``: a check that this dumper reproduces it), normalised by the
  official ``ImgNorm``; ``true_shape`` int32 [[H, W]].
- Two BatchNorm modes, each from freshly loaded weights: ``eval`` (``model.eval()``) and ``official``
  (``model.train()``, as the official evaluation leaves it; all dropout rates are 0).
- Arrays (README "Array names"): inputs; ``patch_embed``, ``encoder`` blocks and out, ``vgg_warp`` /
  ``vgg_desc`` scales, ``decoder`` embed / blocks / out, ``feat16``, ``warp/proj*``, ``warp/gp16_posterior``,
  ``warp/embedding_decoder/*``, ``warp/refiner*/{input,delta_flow,delta_certainty}``, ``warp/out/s*``,
  ``desc_head{1,2}/out/*`` of ``model(view1, view2)`` (hooks); ``sym/*`` of ``two_symmetric_inference``;
  ``post/*``: ``match`` (``match12``; ``match21_inverse`` with ``inverse=True``), mast3r's
  ``extract_correspondences`` (subsample 8, 16) and ``fast_reciprocal_NNs`` (order (1, 2), subsample 8, 4)
  exactly as ``spider.benchmarks`` calls them on CPU.
- ``--res high --fine-size1 HxW --fine-size2 HxW``: also ``high/*``, the high-resolution path of
  ``spider.benchmarks.spider_two_match_path`` (:func:`record_high`) on fine images whose bicubic downscales
  are the ``--size1/2`` images; bench/official/README.md lists its arrays and its three departures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
import types
import zlib

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(HERE, "shims"))

TINY = (
    "SPIDER_two(enc_depth=2, dec_depth=2, enc_embed_dim=1024, dec_embed_dim=768, enc_num_heads=16, "
    "dec_num_heads=12, pos_embed='RoPE100', patch_embed_cls='PatchEmbedDust3R', img_size=(512, 512), "
    "head_type1='warp', head_type2='msfr', freeze='backbone', local_feat_dim=24, desc_mode='norm', "
    "desc_conf_mode=('exp', 0, inf), vgg_pretrained=False, landscape_only=False)"
)
MICRO = (
    "SPIDER_two(enc_depth=2, dec_depth=2, enc_embed_dim=64, dec_embed_dim=48, enc_num_heads=4, "
    "dec_num_heads=4, pos_embed='RoPE100', patch_embed_cls='PatchEmbedDust3R', img_size=(512, 512), "
    "head_type1='warp', head_type2='msfr', freeze='backbone', local_feat_dim=24, desc_mode='norm', "
    "desc_conf_mode=('exp', 0, inf), vgg_pretrained=False, landscape_only=False)"
)
MICRO_OVERRIDES = {
    "enc_embed_dim": 64, "enc_depth": 2, "enc_num_heads": 4, "dec_embed_dim": 48, "dec_depth": 2,
    "dec_num_heads": 4, "vgg_widths": [8, 16, 32, 64], "gp_dim": 32, "feat_dim": 32, "tf_depth": 2,
    "tf_heads": 8, "cls_res": 8, "proj_dims": {"16": 32, "8": 32, "4": 16, "2": 8, "1": 3},
    "disp_dims": {"16": 16, "8": 8, "4": 4, "2": 2, "1": 2}, "corr_radius": {"16": 7, "8": 3, "4": 2},
    "hidden_blocks": 1, "msfr_proj_dims": [32, 16, 16, 8, 8], "msfr_hidden": 16, "local_feat_dim": 24,
}  # fmt: skip
WEIGHT_RULE = """For every state_dict key k with shape S:
rng = numpy.random.default_rng(zlib.crc32(k.encode('utf-8')))   # one generator per key
linear_w  nn.Linear weight [out, in]              rng.standard_normal(S) / sqrt(S[1])
conv_w    nn.Conv2d weight [out, in/groups, kh, kw] rng.standard_normal(S) * sqrt(2 / (S[1]*S[2]*S[3]))
bias      Linear/Conv bias                        rng.standard_normal(S) * 0.02
norm_w    LayerNorm/BatchNorm weight              1 + 0.1 * rng.standard_normal(S)
norm_b    LayerNorm/BatchNorm bias                rng.standard_normal(S) * 0.02
bn_mean   BatchNorm running_mean                  rng.standard_normal(S) * 0.05
bn_var    BatchNorm running_var                   rng.uniform(0.5, 1.5, S)
bn_count  BatchNorm num_batches_tracked           0 (int64 scalar)
param     any other nn.Parameter (mask_token)     rng.standard_normal(S) * 0.02
draws are float64, then cast to float32"""


def build_micro_parts(torch, nn, o):
    """Install micro-width builders into the official modules (head_factory's warp head, the MSFR widths,
    torchvision's vgg19_bn trunk) before ``SPIDER_two`` is constructed. Same classes, smaller widths."""
    import spider.heads as heads
    import spider.model as smodel
    import torchvision.models.vgg as tv_vgg
    from spider.dino import Block, MemEffAttention
    from spider.roma import GP, ConvRefiner, CosKernel, Decoder, TransformerDecoder

    w = o["vgg_widths"]
    cfg = [w[0], w[0], "M", w[1], w[1], "M", *[w[2]] * 4, "M", *[w[3]] * 4, "M"]

    class _VGG:
        def __init__(self):
            self.features = tv_vgg.make_layers(cfg, batch_norm=True)

    smodel.tvm = type("tvm", (), {"vgg19_bn": staticmethod(lambda pretrained=False: _VGG())})

    enc, dec = o["enc_embed_dim"], o["dec_embed_dim"]
    pd, dd, cr, hb = o["proj_dims"], o["disp_dims"], o["corr_radius"], o["hidden_blocks"]
    orig_factory = heads.head_factory

    def head_factory(head_type, net):
        patch_size = net.patch_embed.patch_size
        patch_size = patch_size[0] if isinstance(patch_size, tuple) else patch_size
        if head_type == "warp":
            ddim = o["gp_dim"] + o["feat_dim"]
            blocks = [Block(ddim, o["tf_heads"], attn_class=MemEffAttention) for _ in range(o["tf_depth"])]
            coord = TransformerDecoder(nn.Sequential(*blocks), ddim, o["cls_res"] ** 2 + 1, is_classifier=True,
                                       pos_enc=False)  # fmt: skip
            refiners = {}
            for s in ("16", "8", "4", "2", "1"):
                r = cr.get(s)
                d = 2 * pd[s] + dd[s] + ((2 * r + 1) ** 2 if r else 0)
                kw = dict(local_corr_radius=r, corr_in_other=True) if r else {}
                refiners[s] = ConvRefiner(d, d, 3, kernel_size=5, dw=True, hidden_blocks=hb, displacement_emb="linear",
                                          displacement_emb_dim=dd[s], disable_local_corr_grad=True, bn_momentum=0.01,
                                          **kw)  # fmt: skip
            gp16 = GP(CosKernel, T=0.2, learn_temperature=False, only_attention=False, gp_dim=o["gp_dim"],
                      basis="fourier", no_cov=True)  # fmt: skip
            ins = {"16": enc + dec, "8": w[3], "4": w[2], "2": w[1], "1": w[0]}
            proj = nn.ModuleDict({s: nn.Sequential(nn.Conv2d(ins[s], pd[s], 1, 1), nn.BatchNorm2d(pd[s])) for s in ins})
            decoder = Decoder(coord, nn.ModuleDict({"16": gp16}), proj, nn.ModuleDict(refiners), detach=True,
                              scales=["16", "8", "4", "2", "1"], displacement_dropout_p=0.0,
                              gm_warp_dropout_p=0.0)  # fmt: skip
            return heads.WarpHead(decoder, patch_size)
        if head_type == "msfr":
            m = orig_factory(head_type, net)  # built with the released widths, then its parts replaced
            in_dims = (enc + dec, w[3], w[2], w[1], w[0])
            pj, hid = o["msfr_proj_dims"], o["msfr_hidden"]
            m.proj_blocks = nn.ModuleList([heads.ResidualBottleneck(in_dims[i], pj[i]) for i in range(5)])
            m.to_hidden = nn.ModuleList([nn.Conv2d(pj[i], hid, 1, bias=False) for i in range(5)])
            for name in ("fuse16_8", "fuse8_4", "fuse4_2", "fuse2_1"):
                setattr(m, name, heads.FusionGate(hid, cond_conf=False))
            m.head_desc = nn.Sequential(nn.Conv2d(hid, hid, 3, padding=1), nn.ReLU(inplace=True),
                                        nn.Conv2d(hid, net.local_feat_dim, 1))  # fmt: skip
            m.head_conf = nn.Sequential(nn.Conv2d(hid, hid, 3, padding=1), nn.ReLU(inplace=True),
                                        nn.Conv2d(hid, 1, 1))  # fmt: skip
            return m
        return orig_factory(head_type, net)

    smodel.head_factory = head_factory


def kinds_of(model, nn):
    kinds = {}
    for mname, mod in model.named_modules():
        pre = mname + "." if mname else ""
        for pname, _ in mod.named_parameters(recurse=False):
            key = pre + pname
            if isinstance(mod, nn.Linear):
                kinds[key] = "linear_w" if pname == "weight" else "bias"
            elif isinstance(mod, nn.Conv2d):
                kinds[key] = "conv_w" if pname == "weight" else "bias"
            elif isinstance(mod, (nn.LayerNorm, nn.BatchNorm2d, nn.GroupNorm)):
                kinds[key] = "norm_w" if pname == "weight" else "norm_b"
            else:
                kinds[key] = "param"
        for bname, _ in mod.named_buffers(recurse=False):
            key = pre + bname
            if isinstance(mod, nn.BatchNorm2d):
                kinds[key] = {"running_mean": "bn_mean", "running_var": "bn_var", "num_batches_tracked": "bn_count"}[
                    bname
                ]
    return kinds


def rule_state_dict(manifest, kinds, np):
    sd = {}
    for k, (shape, _dtype) in manifest.items():
        rng = np.random.default_rng(zlib.crc32(k.encode("utf-8")))
        s, kind = tuple(shape), kinds[k]
        if kind == "linear_w":
            v = rng.standard_normal(s) / math.sqrt(s[1])
        elif kind == "conv_w":
            v = rng.standard_normal(s) * math.sqrt(2 / (s[1] * s[2] * s[3]))
        elif kind in ("bias", "norm_b", "param"):
            v = rng.standard_normal(s) * 0.02
        elif kind == "norm_w":
            v = 1 + 0.1 * rng.standard_normal(s)
        elif kind == "bn_mean":
            v = rng.standard_normal(s) * 0.05
        elif kind == "bn_var":
            v = rng.uniform(0.5, 1.5, s)
        elif kind == "bn_count":
            sd[k] = np.zeros(s, np.int64)
            continue
        else:
            raise ValueError(f"{k}: unknown kind {kind}")
        sd[k] = v.astype(np.float32)
    return sd


def make_image(np, h, w, seed):
    """Smoothed uint8 noise: random content with some spatial structure (so descriptors match somewhere)."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((h // 4 + 2, w // 4 + 2, 3))
    x = np.kron(x, np.ones((4, 4, 1)))[:h, :w] + 0.5 * rng.standard_normal((h, w, 3))
    x = (x - x.min()) / (x.max() - x.min())
    return (255 * x).round().astype(np.uint8)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="OUT.npz (OUT.json is written beside it)")
    ap.add_argument("--size1", default="64x96", help="HxW of image 1 (multiples of 16)")
    ap.add_argument("--size2", default="64x80", help="HxW of image 2")
    ap.add_argument("--seed1", type=int, default=11)
    ap.add_argument("--seed2", type=int, default=12)
    ap.add_argument("--model", choices=("micro", "tiny"), default="micro")
    ap.add_argument("--images-from", help="take input/img{1,2}_uint8 from this fixture instead of seeds")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--detail", choices=("full", "min"), default="full",
                    help="min: only inputs, encoder/decoder out, feat16, vgg scales, sym/* and post/* (a small file; "
                    "warp/out and desc_head*/out equal sym/corresps12 and sym/res11|res21, checked); with --res "
                    "high also without the VGG scales and descriptor vectors (desc_conf and matches stay)")  # fmt: skip
    ap.add_argument("--res", choices=("low", "high"), default="low",
                    help="high: also the high-resolution path (two_symmetric_inference_upsample, match_upsample, "
                    "the crop pairs of coarse_to_fine) on fine images of --fine-size1/2, the --size1/2 images being "
                    "their bicubic downscales")  # fmt: skip
    ap.add_argument("--fine-size1", default="128x192", help="HxW of fine image 1 (--res high)")
    ap.add_argument("--fine-size2", default="128x160", help="HxW of fine image 2 (--res high)")
    ap.add_argument("--micro-manifest", default=os.path.join(REPO, "tests", "data", "micro.json"))
    return ap.parse_args(argv)


def npy(t):
    return t.detach().float().numpy().copy() if t.is_floating_point() else t.detach().numpy().copy()


def build_model(args, torch, nn, np):
    """``(model, config, manifest, kinds, weights)``: the official model of ``--model`` (the micro widths
    installed first), its key/shape/dtype manifest and weight kinds (for micro checked against
    ``--micro-manifest`` when it exists), and the weights of the fixture weight rule."""
    if args.model == "micro":
        build_micro_parts(torch, nn, MICRO_OVERRIDES)
    import spider.model as smodel

    config = MICRO if args.model == "micro" else TINY
    model = eval(config, {"SPIDER_two": smodel.SPIDER_two, "inf": float("inf")})
    sd0 = model.state_dict()
    manifest = {k: [list(v.shape), str(v.dtype).replace("torch.", "")] for k, v in sd0.items()}
    kinds = kinds_of(model, nn)
    assert set(kinds) == set(manifest), sorted(set(manifest) ^ set(kinds))[:5]
    if args.model == "micro" and os.path.isfile(args.micro_manifest):
        ref = json.load(open(args.micro_manifest))
        want = {k: v[0] for k, v in ref["manifest"].items()}
        got = {k: v[0] for k, v in manifest.items()}
        assert got == want, (sorted(set(got) ^ set(want))[:5], [k for k in got if got.get(k) != want.get(k)][:5])
        bad = [k for k in kinds if kinds[k] != ref["kinds"][k]]
        assert not bad, bad[:5]
    weights = {k: torch.from_numpy(v) for k, v in rule_state_dict(manifest, kinds, np).items()}
    return model, config, manifest, kinds, weights


def load_views(args, official, arrays: dict):
    """``(view1, view2, imgs, seeds)``: the image pair (``--images-from``, else made from the seeds),
    normalised and collated as the official code does; the inputs go to ``arrays``."""
    import numpy as np
    import PIL.Image
    import torch

    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in (args.size1, args.size2)]
    if args.images_from:
        src = np.load(args.images_from)
        imgs = [src["input/img1_uint8"], src["input/img2_uint8"]]
        seeds = [None, None]
    elif args.res == "high":  # the coarse images are the fine ones downscaled, as the official resize does
        seeds = [args.seed1, args.seed2]
        fine = fine_images(args)
        imgs = [np.asarray(PIL.Image.fromarray(f).resize((w, h), PIL.Image.BICUBIC)) for f, (h, w) in zip(fine, sizes)]
    else:
        seeds = [args.seed1, args.seed2]
        imgs = [make_image(np, h, w, s) for (h, w), s in zip(sizes, seeds)]
    views = []
    for i, im in enumerate(imgs):
        pil = PIL.Image.fromarray(im)
        views.append(dict(img=official.ImgNorm(pil)[None], true_shape=torch.from_numpy(np.int32([pil.size[::-1]])),
                          idx=i, instance=str(i)))  # fmt: skip
        arrays[f"input/img{i + 1}_uint8"] = im
        arrays[f"input/img{i + 1}"] = views[-1]["img"].numpy()
        arrays[f"input/true_shape{i + 1}"] = views[-1]["true_shape"].numpy()
    view1, view2 = official.collate_with_cat([(views[0], views[1])])
    return view1, view2, imgs, seeds


def fine_images(args) -> list:
    """The fine uint8 images of ``--res high``: ``input/fine/img*_uint8`` of ``--images-from``, else made from
    the seeds at ``--fine-size1/2``."""
    import numpy as np

    if args.images_from:
        src = np.load(args.images_from)
        return [src["input/fine/img1_uint8"], src["input/fine/img2_uint8"]]
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in (args.fine_size1, args.fine_size2)]
    return [make_image(np, h, w, s) for (h, w), s in zip(sizes, (args.seed1, args.seed2))]


def load_fine_views(args, official, arrays: dict):
    """``(fine_view1, fine_view2)`` of ``--res high``, normalised and collated as :func:`load_views`'s; the
    inputs go to ``arrays`` (``input/fine/*``), with ``input/fine/crop_maxdim``: the crop windows' long side,
    the coarse images' long side (as the official 512 for its coarse size 512)."""
    import numpy as np
    import PIL.Image
    import torch

    views = []
    for i, im in enumerate(fine_images(args)):
        pil = PIL.Image.fromarray(im)
        views.append(dict(img=official.ImgNorm(pil)[None], true_shape=torch.from_numpy(np.int32([pil.size[::-1]])),
                          idx=i, instance=str(i)))  # fmt: skip
        arrays[f"input/fine/img{i + 1}_uint8"] = im
        arrays[f"input/fine/img{i + 1}"] = views[-1]["img"].numpy()
        arrays[f"input/fine/true_shape{i + 1}"] = views[-1]["true_shape"].numpy()
    coarse = [arrays[f"input/img{i}_uint8"].shape[:2] for i in (1, 2)]
    arrays["input/fine/crop_maxdim"] = np.int64(max(max(c) for c in coarse))
    return official.collate_with_cat([(views[0], views[1])])


def hooked_forward(model, view1, view2):
    """``model(view1, view2)`` with forward hooks on every part the fixture records: ``(rec, corresps,
    res1, res2)``, ``rec`` the hooked outputs (inputs, for the pre-hooks) by name, one entry per call."""
    import torch

    rec: dict = {}
    hooks = []

    def grab(name, pre=False):
        def hook(_m, inp, out=None):
            rec.setdefault(name, []).append(inp if pre else out)

        return hook

    hooks.append(model.patch_embed.register_forward_hook(grab("patch_embed")))
    for i, b in enumerate(model.enc_blocks):
        hooks.append(b.register_forward_hook(grab(f"enc{i}")))
    hooks.append(model.enc_norm.register_forward_hook(grab("enc_norm")))
    hooks.append(model.cnn1.register_forward_hook(grab("cnn1")))
    hooks.append(model.cnn2.register_forward_hook(grab("cnn2")))
    hooks.append(model.decoder_embed.register_forward_hook(grab("dec_embed")))
    for i, (b1, b2) in enumerate(zip(model.dec_blocks, model.dec_blocks2)):
        hooks.append(b1.register_forward_hook(grab(f"dec1_{i}")))
        hooks.append(b2.register_forward_hook(grab(f"dec2_{i}")))
    hooks.append(model.dec_norm.register_forward_hook(grab("dec_norm")))
    wd = model.downstream_headwarp.decoder
    for s, p in wd.proj.items():
        hooks.append(p.register_forward_hook(grab(f"proj{s}")))
    hooks.append(wd.gps["16"].register_forward_hook(grab("gp16")))
    hooks.append(wd.embedding_decoder.register_forward_hook(grab("emb")))
    for s, r in wd.conv_refiner.items():
        hooks.append(r.block1.register_forward_pre_hook(grab(f"ref{s}_in", pre=True)))
        hooks.append(r.register_forward_hook(grab(f"ref{s}")))
    with torch.no_grad():
        corresps, res1, res2 = model(view1, view2)
    for h in hooks:
        h.remove()
    return rec, corresps, res1, res2


def record_hooked(model, rec: dict, P: str, arrays: dict) -> None:
    """The hooked parts' arrays of one mode (key prefix ``P``): patch embedding, encoder blocks and out,
    VGG scales, decoder embed / blocks / out, feat16, the warp head's projections, GP, embedding decoder
    and refiners."""
    import numpy as np

    def split(t, k):  # image k (0/1) of a possibly [img1; img2]-batched call
        return t[k : k + 1] if len(rec["patch_embed"]) == 1 else t

    def call(name, k):  # the k-th call when images were encoded separately, else the one call
        c = rec[name]
        return c[0] if len(c) == 1 else c[k]

    wd = model.downstream_headwarp.decoder
    for k in (0, 1):
        x, pos = call("patch_embed", k)
        arrays[P + f"patch_embed/img{k + 1}/tokens"] = npy(split(x, k))
        arrays[P + f"patch_embed/img{k + 1}/pos"] = npy(split(pos, k)).astype(np.int64)
        for i in range(len(model.enc_blocks)):
            arrays[P + f"encoder/img{k + 1}/block{i:02d}"] = npy(split(call(f"enc{i}", k), k))
        arrays[P + f"encoder/img{k + 1}/out"] = npy(split(call("enc_norm", k), k))
        for tag, cnn in (("vgg_warp", "cnn1"), ("vgg_desc", "cnn2")):
            for s, f in zip((1, 2, 4, 8), call(cnn, k)):
                arrays[P + f"{tag}/img{k + 1}/s{s}"] = npy(split(f, k))
        arrays[P + f"decoder/embed/img{k + 1}"] = npy(rec["dec_embed"][k])
        for i in range(len(model.dec_blocks)):
            arrays[P + f"decoder/img{k + 1}/block{i:02d}"] = npy(rec[f"dec{k + 1}_{i}"][0][0])
        arrays[P + f"decoder/img{k + 1}/out"] = npy(rec["dec_norm"][k])
        arrays[P + f"feat16/img{k + 1}"] = np.concatenate(
            [arrays[P + f"encoder/img{k + 1}/out"], arrays[P + f"decoder/img{k + 1}/out"]], -1
        )
        for s in wd.proj:
            arrays[P + f"warp/proj{s}/img{k + 1}"] = npy(rec[f"proj{s}"][k])
    arrays[P + "warp/gp16_posterior"] = npy(rec["gp16"][0])
    gm_cls, gm_cert = rec["emb"][0][:2]
    arrays[P + "warp/embedding_decoder/gm_cls"] = npy(gm_cls)
    arrays[P + "warp/embedding_decoder/gm_certainty"] = npy(gm_cert)
    for s in wd.conv_refiner:
        arrays[P + f"warp/refiner{s}/input"] = npy(rec[f"ref{s}_in"][0][0])
        dflow, dcert = rec[f"ref{s}"][0]
        arrays[P + f"warp/refiner{s}/delta_flow"] = npy(dflow)
        arrays[P + f"warp/refiner{s}/delta_certainty"] = npy(dcert)


def put_corresps(arrays: dict, prefix: str, c) -> None:
    for s, r in c.items():
        for key in ("flow", "certainty", "gm_cls", "gm_certainty"):
            if key in r:
                arrays[prefix + f"/s{s}/{key}"] = npy(r[key])


def record_sym(P: str, c12, c21, res, arrays: dict, checks: dict) -> None:
    """The symmetric inference's arrays of one mode, and its largest difference from the forward pass's."""
    import numpy as np

    put_corresps(arrays, P + "sym/corresps12", c12)
    put_corresps(arrays, P + "sym/corresps21", c21)
    for name, r in zip(("res11", "res21", "res22", "res12"), res):
        arrays[P + f"sym/{name}/desc"] = npy(r["desc"])
        arrays[P + f"sym/{name}/desc_conf"] = npy(r["desc_conf"])
    diff = max(float(np.abs(arrays[P + f"sym/corresps12/{k}"] - arrays[P + f"warp/out/{k}"]).max())
               for k in ("s1/flow", "s1/certainty", "s16/certainty"))  # fmt: skip
    for a, b in (("sym/res11", "desc_head1/out"), ("sym/res21", "desc_head2/out")):
        diff = max(diff, float(np.abs(arrays[P + a + "/desc"] - arrays[P + b + "/desc"]).max()))
    checks[P + "forward_vs_sym_maxabs"] = diff


def record_post(P: str, c12, c21, res, official, arrays: dict) -> None:
    """Post-processing of one mode's symmetric outputs, as spider.benchmarks calls it (device cpu)."""
    import numpy as np

    warp0, cert0 = official.match(c12)
    warp1, cert1 = official.match(c21, inverse=True)
    arrays[P + "post/match12/warp"], arrays[P + "post/match12/certainty"] = npy(warp0), npy(cert0)
    arrays[P + "post/match21_inverse/warp"], arrays[P + "post/match21_inverse/certainty"] = npy(warp1), npy(cert1)
    descs = [r["desc"][0] for r in res]
    qonfs = [r["desc_conf"][0] for r in res]
    for s in (8, 16):
        xy1, xy2, conf = official.extract_correspondences(descs, qonfs, device="cpu", subsample=s)
        p = P + f"post/extract_correspondences_sub{s}/"
        arrays[p + "xy1"], arrays[p + "xy2"] = npy(xy1).astype(np.int64), npy(xy2).astype(np.int64)
        arrays[p + "conf"] = npy(conf)
    for s in (8, 4):
        xy1, xy2 = official.fast_reciprocal_NNs(descs[0], descs[1], subsample_or_initxy1=s, ret_xy=True, device="cpu",
                                                dist="dot", block_size=2**13)  # fmt: skip
        p = P + f"post/fast_reciprocal_NNs_sub{s}/"
        arrays[p + "xy1"], arrays[p + "xy2"] = np.asarray(xy1).astype(np.int64), np.asarray(xy2).astype(np.int64)


def crop(img, cell):
    """Stand-in for ``mast3r.inference.crop``, which ``spider/inference.py`` imports and mast3r @ f5209af lacks
    (spec §9.4): the window at native resolution and its translation back to the image (MASt3R's later
    ``crop``)."""
    import torch

    to_orig = torch.eye(3, device=img.device)
    to_orig[:2, -1] = torch.tensor(cell[:2])
    return img[cell[1] : cell[3], cell[0] : cell[2]], to_orig


def crop_resolution(official, h: int, w: int, maxdim: int) -> list:
    """``get_HW_resolution(h, w, 512)`` (the official forced crop resolution), for a smaller ``maxdim`` the
    same table entry scaled: long side ``maxdim``, short side floored to a multiple of 16 (at least 16)."""
    res = official.get_HW_resolution(h, w, maxdim=512, patchsize=16)
    if maxdim == 512:
        return res
    long, short = max(res), min(res)
    short = max(16, maxdim * short // long // 16 * 16)
    return [maxdim, short] if res[0] == long else [short, maxdim]


def crop_views(official, fine_views, cells: list, resolutions: list) -> list:
    """The query / map crop views of ``coarse_to_fine`` for window pairs ``cells`` (official code, the crop
    stand-in above)."""
    import numpy as np
    import torch

    out = []
    for k, (view, res) in enumerate(zip(fine_views, resolutions)):
        big = view["img"][0].permute(1, 2, 0)
        crops, to_orig = zip(*[crop(big, c[k]) for c in cells])
        crops = torch.stack(crops)
        out.append(dict(img=crops.permute(0, 3, 1, 2), instance=[str(k + 1)] * len(crops),
                        true_shape=torch.from_numpy(np.int32(res)).unsqueeze(0).repeat(len(crops), 1),
                        to_orig=torch.stack(to_orig)))  # fmt: skip
    return out


def record_crops(P: str, model, fine_views, kpts, official, arrays: dict) -> None:
    """``coarse_to_fine`` of ``spider/inference.py`` with the crop windows' long side ``input/fine/crop_maxdim``
    (512 in the official code): the window grids, the selected pairs in order, each pair's descriptors (one
    order, ``onlyfm_forward``), its reciprocal matches (window pixels) and the merged matches. The crop pairs
    run one at a time (``max_batch_size=1``): train-mode BatchNorm statistics per crop pair, as the port."""
    import numpy as np
    import torch

    maxdim = int(arrays["input/fine/crop_maxdim"])
    shapes = [tuple(int(v) for v in view["true_shape"][0]) for view in fine_views]
    res = [crop_resolution(official, h, w, maxdim) for h, w in shapes]
    for k, ((h, w), r) in enumerate(zip(shapes, res)):
        grid = official.c2f._make_overlapping_grid(h, w, maxdim, 0.5)
        arrays[P + f"high/crops/grid{k + 1}"] = official.c2f._norm_windows(grid.astype(float), h, w, r).astype(np.int64)
    bigs = [view["img"][0].permute(1, 2, 0) for view in fine_views]
    pts = [kp.numpy() for kp in kpts]
    pairs = official.c2f.select_pairs_of_crops(*bigs, *pts, maxdim=maxdim, overlap=0.5, forced_resolution=res)
    cells = [(np.asarray(a), np.asarray(b)) for a, b, _ in pairs]
    for k in (0, 1):
        arrays[P + f"high/crops/cells{k + 1}"] = np.array([c[k] for c in cells], np.int64).reshape(-1, 4)
    if not cells:  # the official fallback: the scaled coarse matches
        arrays[P + "high/fine/xy1"], arrays[P + "high/fine/xy2"] = pts
        return
    qv, mv = crop_views(official, fine_views, cells, res)
    out = official.crops_inference([qv, mv], model, "cpu", batch_size=1, verbose=False)
    for k, pred in ((1, out["pred1"]), (2, out["pred2"])):
        arrays[P + f"high/crops/desc{k}"] = npy(pred["desc"])
        arrays[P + f"high/crops/desc_conf{k}"] = npy(pred["desc_conf"])
    xy1, xy2, counts = [], [], []
    for pp1, pp2 in zip(out["pred1"]["desc"], out["pred2"]["desc"]):
        m2, m1 = official.fast_reciprocal_NNs(pp2, pp1, subsample_or_initxy1=8, device="cpu", dist="dot",
                                              block_size=2**13)  # fmt: skip
        xy1.append(np.asarray(m1, np.int64).reshape(-1, 2))
        xy2.append(np.asarray(m2, np.int64).reshape(-1, 2))
        counts.append(len(m1))
    arrays[P + "high/crops/xy1"], arrays[P + "high/crops/xy2"] = np.concatenate(xy1), np.concatenate(xy2)
    arrays[P + "high/crops/counts"] = np.array(counts, np.int64)
    with torch.no_grad():
        f1, f2, conf = official.fine_matching(qv, mv, model, "cpu", max_batch_size=1)
    for name, v in (("xy1", f1), ("xy2", f2)):
        v = npy(v)
        assert np.array_equal(v, np.rint(v)), name  # window pixels plus integer window offsets
        arrays[P + f"high/fine/{name}"] = np.rint(v).astype(np.int64)
    arrays[P + "high/fine/conf"] = npy(conf)


def record_high(P: str, model, views: tuple, fine_views: tuple, official, arrays: dict) -> None:
    """The high-resolution path of one mode (``spider.benchmarks.spider_two_match_path`` with a fine size):
    ``cnn1`` on the fine images, the upsample-mode warps of both directions, ``match_upsample`` and the crop
    pairs (:func:`record_crops`)."""
    import torch

    rec = {}
    encode = model._encode_image_pairs_upsample

    def grab(*a):
        rec["cnn1"] = encode(*a)
        return rec["cnn1"]

    model._encode_image_pairs_upsample = grab
    try:
        (low12, c12, low21, c21), res = official.two_symmetric_inference_upsample(model, *views, *fine_views, "cpu")
    finally:
        del model._encode_image_pairs_upsample
    for k, feats in enumerate(rec["cnn1"]):
        for s, f in zip((1, 2, 4, 8), feats):
            arrays[P + f"high/vgg_warp/img{k + 1}/s{s}"] = npy(f)
    put_corresps(arrays, P + "high/corresps12", c12)
    put_corresps(arrays, P + "high/corresps21", c21)
    for name, c, low, inv in (("match12", c12, low12, False), ("match21_inverse", c21, low21, True)):
        warp, cert = official.match_upsample(c, low, inverse=inv)
        arrays[P + f"high/{name}/warp"], arrays[P + f"high/{name}/certainty"] = npy(warp), npy(cert)
    # the coarse descriptor matches (stride 8) scaled to the fine images, as spider_two_match_path
    pts1, pts2, _ = official.extract_correspondences([r["desc"][0] for r in res], [r["desc_conf"][0] for r in res],
                                                     device="cpu", subsample=8)  # fmt: skip
    kpts = []
    for pts, view, fine in zip((pts1, pts2), views, fine_views):
        (hc, wc), (hf, wf) = view["true_shape"][0], fine["true_shape"][0]
        kpts.append(torch.stack(((wf / wc) * pts[..., 0], (hf / hc) * pts[..., 1]), -1))
    arrays[P + "high/coarse/kpts1"], arrays[P + "high/coarse/kpts2"] = npy(kpts[0]), npy(kpts[1])
    record_crops(P, model, fine_views, kpts, official, arrays)


def dump_mode(mode: str, model, weights: dict, views: tuple, official, arrays: dict, checks: dict,
              fine_views=None) -> None:  # fmt: skip
    """Every array of one BatchNorm mode (``eval``: ``model.eval()``; ``official``: ``model.train()``), each
    run from freshly loaded weights (train-mode BN updates the running stats); with ``fine_views`` also the
    high-resolution path (:func:`record_high`)."""
    import numpy as np

    P = mode + "/"
    model.load_state_dict(weights)
    model.eval() if mode == "eval" else model.train()
    rec, corresps, res1, res2 = hooked_forward(model, *views)
    record_hooked(model, rec, P, arrays)
    put_corresps(arrays, P + "warp/out", corresps)
    for h, r in (("desc_head1", res1), ("desc_head2", res2)):
        arrays[P + f"{h}/out/desc"] = npy(r["desc"])
        arrays[P + f"{h}/out/desc_conf"] = npy(r["desc_conf"])
    cls = arrays[P + "warp/out/s16/gm_cls"]
    top = np.sort(cls, axis=1)
    checks[P + "gm_cls_min_top1_minus_top2_logit"] = float((top[:, -1] - top[:, -2]).min())

    # the symmetric inference, from freshly loaded weights (train-mode BN updated the running stats)
    model.load_state_dict(weights)
    model.eval() if mode == "eval" else model.train()
    (c12, c21), res = official.two_symmetric_inference(model, *views, "cpu")
    record_sym(P, c12, c21, res, arrays, checks)
    record_post(P, c12, c21, res, official, arrays)
    if fine_views is not None:  # the high-resolution path, from freshly loaded weights
        model.load_state_dict(weights)
        model.eval() if mode == "eval" else model.train()
        record_high(P, model, views, fine_views, official, arrays)


def write_fixture(args, arrays: dict, checks: dict, info: dict) -> None:
    """``OUT.npz`` (``--detail min``: the small set) and ``OUT.json`` beside it: provenance, images, modes,
    the weight rule, checks, a summary of every array, manifest and kinds. ``info``: ``config``, ``imgs``,
    ``seeds``, ``t0``, ``manifest``, ``kinds``, ``torch_version``."""
    import numpy as np

    imgs, seeds = info["imgs"], info["seeds"]
    if args.detail == "min":
        drop = ("/patch_embed/", "/block", "/warp/", "/desc_head", "/decoder/embed/")
        arrays = {k: v for k, v in arrays.items() if k.startswith("input/") or not any(d in k for d in drop)}
    if args.detail == "min" and args.res == "high":
        # descriptor vectors are checked through the exact matches; high/match*/warp holds the scale-1 flows
        drop = ("/vgg_warp/", "/vgg_desc/", "/crops/desc1", "/crops/desc2")
        flow1 = re.compile(r"/high/corresps\d+/s1/flow$")
        arrays = {
            k: v for k, v in arrays.items() if not (any(d in k for d in drop) or k.endswith("/desc") or flow1.search(k))
        }
    for k, v in arrays.items():
        if np.issubdtype(v.dtype, np.floating):
            assert np.isfinite(v).all(), k
    out = args.out if args.out.endswith(".npz") else args.out + ".npz"
    np.savez_compressed(out, **arrays)
    summary = {}
    for k, v in arrays.items():
        e = {"shape": list(v.shape), "dtype": str(v.dtype)}
        if np.issubdtype(v.dtype, np.floating) and v.size:
            e.update(mean=float(v.mean()), std=float(v.std()), min=float(v.min()), max=float(v.max()))
        summary[k] = e
    meta = {
        "fixture": os.path.basename(out)[:-4],
        "producer": "bench/official/dump_fixture.py (spider_jax repo) running Zhimin00/spider@504bd3c, "
        f"naver/mast3r@f5209af, torch {info['torch_version']}, CPU float32",
        "config": info["config"],
        "config_kind": args.model,
        "images": {
            "img1": {"H": int(imgs[0].shape[0]), "W": int(imgs[0].shape[1]), "seed": seeds[0]},
            "img2": {"H": int(imgs[1].shape[0]), "W": int(imgs[1].shape[1]), "seed": seeds[1]},
            "generator": f"images of {args.images_from}" if args.images_from else "dump_fixture.make_image",
            "normalization": "ImgNorm: ToTensor (/255) then Normalize(mean=0.5, std=0.5) -> [-1,1]",
        },
        "modes": {"eval": "model.eval()", "official": "model.train() (weights reloaded before every run)"},
        "weight_rule": WEIGHT_RULE,
        "detail_levels": {"eval": args.detail, "official": args.detail},
        "checks": checks,
        "total_s": time.perf_counter() - info["t0"],
        "array_summary": summary,
        "manifest": info["manifest"],
        "kinds": info["kinds"],
    }
    if args.model == "micro":
        meta["micro_overrides"] = MICRO_OVERRIDES
    if args.res == "high":
        meta["high"] = {
            "fine": {f"img{i}": list(arrays[f"input/fine/img{i}_uint8"].shape[:2]) for i in (1, 2)},
            "crop_maxdim": int(arrays["input/fine/crop_maxdim"]),
            "coarse_images": "the fine images downscaled (Pillow bicubic)" if not args.images_from else None,
            "crops": "coarse_to_fine with crop windows of long side crop_maxdim (official: 512, as its coarse "
            "size), mast3r.inference.crop replaced by a stand-in (spec 9.4), crop pairs run one at a time",
        }
    with open(out[:-4] + ".json", "w") as f:
        json.dump(meta, f, indent=0)
    print(f"wrote {out} ({len(arrays)} arrays, {os.path.getsize(out) / 1e6:.2f} MB); checks {checks}")


def main(argv=None) -> int:
    args = parse_args(argv)

    import warnings

    warnings.filterwarnings("ignore")
    import numpy as np
    import official_shims  # noqa: F401  (sys.path + import stubs; see README.md)
    import torch
    import torch.nn as nn

    torch.set_num_threads(args.threads)
    from spider.inference import crops_inference, fine_matching, two_symmetric_inference
    from spider.inference import two_symmetric_inference_upsample  # isort: skip

    # isort: split
    import mast3r.utils.coarse_to_fine as c2f
    from dust3r.utils.device import collate_with_cat
    from mast3r.cloud_opt.sparse_ga import extract_correspondences
    from mast3r.fast_nn import fast_reciprocal_NNs
    from spider.utils.image import ImgNorm

    try:
        import kornia  # noqa: F401
    except ImportError:  # spider.utils.utils imports it at module level; only a pose helper uses it
        sys.modules["kornia"] = types.ModuleType("kornia")
    from dust3r_visloc.datasets.utils import get_HW_resolution
    from spider.utils.utils import match, match_upsample

    official = types.SimpleNamespace(
        two_symmetric_inference=two_symmetric_inference, collate_with_cat=collate_with_cat, ImgNorm=ImgNorm,
        extract_correspondences=extract_correspondences, fast_reciprocal_NNs=fast_reciprocal_NNs, match=match,
        two_symmetric_inference_upsample=two_symmetric_inference_upsample, match_upsample=match_upsample, c2f=c2f,
        crops_inference=crops_inference, fine_matching=fine_matching, get_HW_resolution=get_HW_resolution,
    )  # fmt: skip
    t0 = time.perf_counter()
    model, config, manifest, kinds, weights = build_model(args, torch, nn, np)
    arrays: dict = {}
    view1, view2, imgs, seeds = load_views(args, official, arrays)
    fine_views = load_fine_views(args, official, arrays) if args.res == "high" else None
    checks: dict = {}
    for mode in ("eval", "official"):
        dump_mode(mode, model, weights, (view1, view2), official, arrays, checks, fine_views)
    info = dict(config=config, imgs=imgs, seeds=seeds, t0=t0, manifest=manifest, kinds=kinds)
    write_fixture(args, arrays, checks, info | {"torch_version": torch.__version__})
    return 0


if __name__ == "__main__":
    sys.exit(main())
