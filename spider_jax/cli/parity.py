"""``spider-parity`` (``python -m spider_jax.parity``): compare spider_jax against the official PyTorch outputs
stored in a fixture.

    spider-parity FIXTURE.npz [--mode eval|official|both] [--weights CKPT_DIR] [--x64] [-v]

The tolerances and what each is measured from: :mod:`spider_jax.parity`. Exit status 0 only when every compared
array is within its tolerance, 1 when one is not, 2 on an unreadable fixture or a refused option. The library
functions are looked up through :mod:`spider_jax.parity` when called (tests replace some of them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from spider_jax import parity
from spider_jax.parity import FLOOR, MODES, NOISE_TABLE, RTOL_FINE, SHARED_FIXTURES, K


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-parity", description=parity.__doc__.split("\n\n")[0])
    ap.add_argument("fixture", help="a model fixture .npz (its .json must sit beside it)")
    ap.add_argument(
        "--mode",
        choices=(*MODES, "both"),
        default="both",
        help="BatchNorm mode(s) to check: eval, official or both (default)",
    )
    ap.add_argument("--weights", help="a converted spider_jax checkpoint instead of the fixture weight rule")
    ap.add_argument("--x64", action="store_true", help="run the port in float64 (shows the reference's own noise)")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every array, not only failures")
    what = (
        f"MAINTAINERS ONLY: store the noise of one of the shared fixtures ({', '.join(SHARED_FIXTURES)}) in "
        f"{NOISE_TABLE.name}. It derives tolerances from the fixture's own reference outputs, so it can not "
        "vouch for a new fixture; a fixture without an entry is judged by the unseen-fixture rule"
    )
    ap.add_argument("--measure-noise", action="store_true", help=what)
    return ap


def _measure_noise_cli(args, modes) -> int | None:
    """``--measure-noise``: refuse what it must not do (exit status 2), else store the noise (``None``)."""
    if args.weights or args.x64:
        print("error: --measure-noise uses the fixture weight rule and runs both precisions", file=sys.stderr)
        return 2
    if Path(args.fixture).name not in SHARED_FIXTURES:
        print(
            f"error: --measure-noise is for regenerating the shared fixtures' table ({', '.join(SHARED_FIXTURES)}):"
            " it takes the tolerance from the fixture's own reference outputs, so a port with a real mistake"
            " would pass itself. Run without it: a fixture without stored noise gets the unseen-fixture rule.",
            file=sys.stderr,
        )
        return 2
    print(
        "warning: --measure-noise stores tolerances taken from this fixture's reference outputs; only do this"
        " for a shared fixture produced by the official code, never to make a failing check pass",
        file=sys.stderr,
    )
    try:
        entry = parity.measure_noise(args.fixture, modes)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{Path(args.fixture).name}: measured the noise of {len(entry['arrays'])} arrays into {NOISE_TABLE}")
    return None


def _tolerance_rule(noise, e_ours) -> str:
    if noise is not None:
        return f"stored noise, max({FLOOR:g}, {K:g} x (e_ref + e_ours))"
    if e_ours is not None:
        return (
            f"unseen fixture: max({FLOOR:g}, {K:g} x (e_ours + max(rho x e_ours, e_max))), e_ours from our float64 "
            "pass, rho / e_max learnt per array class from the shared fixtures"
        )
    return f"stage rule {FLOOR:g} ({RTOL_FINE:g} scales 2, 1, dense matches; no float64 pass with --weights/--x64)"


def _compare_all(arrays, ours, modes, tol_of, verbose: bool, e_ours) -> dict:
    """Compare every reference array of ``modes`` with ours; prints failures (every array with ``verbose``)."""
    compared, skipped, worst, headroom, failed = 0, {}, (0.0, ""), (0.0, ""), []
    for mode in modes:
        for name in sorted(k for k in arrays if k.startswith(mode + "/")):
            if name not in ours:
                skipped[name] = "no counterpart"
                continue
            err, rel = parity.compare(arrays[name], ours[name])
            compared += 1
            tol = 0.0 if np.issubdtype(arrays[name].dtype, np.integer) else tol_of(name)
            ok = rel <= tol
            if rel > worst[0]:
                worst = (rel, name)
            if tol and rel / tol > headroom[0]:
                headroom = (rel / tol, name)
            if not ok:
                failed.append(name)
            if verbose or not ok:
                extra = f" e_ours={e_ours[name]:.1e}" if e_ours and name in e_ours else ""
                print(f"{'ok  ' if ok else 'FAIL'} {name:60s} max_abs={err:.3e} rel={rel:.3e} tol={tol:.1e}{extra}")
    return {"compared": compared, "skipped": skipped, "worst": worst, "headroom": headroom, "failed": failed}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    modes = MODES if args.mode == "both" else (args.mode,)
    if args.measure_noise and (status := _measure_noise_cli(args, modes)) is not None:
        return status
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    try:
        arrays, meta = parity.load_fixture(args.fixture)
        model = parity.build_model(meta, args.weights, args.x64)
        noise = parity.fixture_noise(args.fixture)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ours = {}
    for mode in modes:
        run = parity.run_mode(model, arrays, mode, np.float64 if args.x64 else np.float32)
        ours.update({f"{mode}/{k}": v for k, v in run.items()})
    del model
    e_ours = bounds = None
    if noise is None and not args.x64 and not args.weights:
        # unseen fixture: our own float32 error on its inputs (a float64 pass; no reference output is used)
        e_ours, bounds = parity.our_noise(ours, parity.run_x64(meta, arrays, modes)), parity.learnt_bounds()
    r = _compare_all(arrays, ours, modes, lambda n: parity.tolerance(n, noise, e_ours, bounds), args.verbose, e_ours)
    reasons: dict = {}
    for reason in r["skipped"].values():
        reasons[reason] = reasons.get(reason, 0) + 1
    why = ", ".join(f"{n} {reason}" for reason, n in reasons.items()) or "none"
    (worst, worst_name), (head, head_name) = r["worst"], r["headroom"]
    print(
        f"{Path(args.fixture).name}: compared {r['compared']} arrays, {len(r['failed'])} failed, skipped "
        f"{len(r['skipped'])} ({why}); worst rel error {worst:.2e} ({worst_name}); worst error/tolerance "
        f"{head:.2f} ({head_name}); tolerance: {_tolerance_rule(noise, e_ours)}"
    )
    return 0 if not r["failed"] and r["compared"] else 1
