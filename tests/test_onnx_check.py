""":mod:`spider_jax.export.onnx`: the exported pass runs once for all outputs (one call per output would
trace the whole pass ``len(OUTPUTS)`` times into the ONNX graph), the module imports without the ``[onnx]``
extra and says which extra a missing package belongs to, and the command line parses both commands."""

from __future__ import annotations

import pytest

from spider_jax.cli import onnx as cli
from spider_jax.export import OUTPUTS
from spider_jax.export import onnx as check


def test_jax_pass_calls_the_pass_once_for_all_outputs(monkeypatch):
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


def test_a_missing_package_names_the_onnx_extra():
    with pytest.raises(ImportError, match=r"\[onnx\] extra"):
        check.require("spider_jax_no_such_package")


def test_the_command_line_parses_both_commands():
    args = cli.build_parser().parse_args(["check", "--size", "48x64", "--cg", "12", "--sweep", "8,16"])
    fields = {k: v for k, v in vars(args).items() if k != "command"}
    opts = check.CheckOptions(**fields)
    assert (opts.size, opts.cg, opts.sweep, opts.gp_sweep) == ((48, 64), 12, (8, 16), ())
    args = cli.build_parser().parse_args(["time", "g.onnx", "--threads", "2", "--opt-level", "basic"])
    assert (args.model, args.threads, args.opt_level, args.runs) == ("g.onnx", 2, "basic", 3)
    assert set(cli.LEVELS) == set(check.LEVELS)
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["check", "--size", "48"])


def test_every_option_has_a_help_string():
    parser = cli.build_parser()
    subs = next(a for a in parser._actions if a.dest == "command").choices
    for name, sub in subs.items():
        missing = [a.dest for a in sub._actions if a.dest != "help" and not a.help]
        assert not missing, (name, missing)


def test_a_graph_that_is_not_there_is_a_clean_error(tmp_path, capsys):
    assert cli.main(["time", str(tmp_path / "none.onnx")]) == 2
    assert "no ONNX file" in capsys.readouterr().err
