"""``bench/onnx/check.py``'s pass runs once for all outputs (#22: one call per output traced the whole pass
``len(OUTPUTS)`` times into the ONNX graph, 8 copies, which ONNX Runtime could not run in 19 GiB)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from spider_jax.export import OUTPUTS

CHECK = Path(__file__).resolve().parents[1] / "bench" / "onnx" / "check.py"


def test_jax_pass_calls_the_pass_once_for_all_outputs(monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_onnx_check", CHECK)
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    calls = []

    def pass_function(graphdef, treedef, names):
        def f(weights, img0, img1):
            calls.append((img0, img1))
            return {k: i for i, k in enumerate(OUTPUTS)}

        return f

    monkeypatch.setattr(check, "set_gp_solver", lambda *args: None)
    monkeypatch.setattr(check, "split_weights", lambda model: (None, None, {"w": 0}))
    monkeypatch.setattr(check, "pass_function", pass_function)
    assert check.jax_pass(object(), "cg", 4)("a", "b") == tuple(range(len(OUTPUTS)))
    assert calls == [("a", "b")]
