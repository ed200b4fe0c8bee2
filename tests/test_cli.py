"""The command surface: every ``[project.scripts]`` entry point is ``spider-<command>`` ->
``spider_jax.cli.<module>:main``, documents every option in ``--help``, and the older spellings (the root
scripts, ``python -m`` of the library modules) run the same commands; ``import spider_jax`` is cheap and
re-exports the public API on first use."""

from __future__ import annotations

import argparse
import importlib
import os
import runpy
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]

# the older spellings -> the cli module they run
ROOT_SCRIPTS = {"train.py": "train", "eval.py": "eval", "calibrate.py": "calibrate", "convert_weights.py": "convert"}
PYTHON_M = {
    "spider_jax.demo": "match",
    "spider_jax.export": "export",
    "spider_jax.aot": "aot",
    "spider_jax.parity": "parity",
    "spider_jax.bench": "bench",
    "spider_jax.data.from_colmap": "from_colmap",
    "spider_jax.train.weights": "train_weights",
    "spider_jax.eval.report": "report",
    "spider_jax.app": "app",
}


def _cli(module: str):
    return importlib.import_module(f"spider_jax.cli.{module}")


def test_one_naming_convention():
    assert SCRIPTS, "pyproject.toml declares no [project.scripts]"
    for name, target in SCRIPTS.items():
        module = name.removeprefix("spider-").replace("-", "_")
        assert name.startswith("spider-") and target == f"spider_jax.cli.{module}:main", (name, target)
    listed = (ROOT / "spider_jax" / "cli" / "__init__.py").read_text()
    assert all(f"* ``{name}``" in listed for name in SCRIPTS), "spider_jax/cli/__init__.py lists every command"
    modules = {target.partition(":")[0].rpartition(".")[2] for target in SCRIPTS.values()}
    assert set(ROOT_SCRIPTS.values()) | set(PYTHON_M.values()) <= modules
    files = {p.stem for p in (ROOT / "spider_jax" / "cli").glob("*.py") if not p.name.startswith("_")}
    assert files == modules, f"cli modules without an entry point: {sorted(files - modules)}"


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help_documents_every_option(name, capsys):
    module_name, _, func = SCRIPTS[name].partition(":")
    module = importlib.import_module(module_name)
    parser = module.build_parser()
    assert parser.prog == name
    undocumented = [
        a.option_strings[0] if a.option_strings else a.dest
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()
    ]
    assert not undocumented, f"{name}: options without help: {undocumented}"
    no_default = [  # an option with a default says what it is
        a.option_strings[0]
        for a in parser._actions
        if a.default not in (None, False, [], "", argparse.SUPPRESS) and "default" not in (a.help or "")
    ]
    assert not no_default, f"{name}: options whose help does not give the default: {no_default}"
    with pytest.raises(SystemExit) as exit_:
        getattr(module, func)(["--help"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: {name}")


@pytest.mark.parametrize("script", sorted(ROOT_SCRIPTS))
def test_root_scripts_run_the_commands(script, monkeypatch, capsys):
    """``python train.py --help`` etc. (run in this process as ``__main__``), and ``import train`` gives the
    command's ``main``."""
    cli = _cli(ROOT_SCRIPTS[script])
    monkeypatch.syspath_prepend(str(ROOT))
    assert importlib.import_module(script.removesuffix(".py")).main is cli.main
    monkeypatch.setattr(sys, "argv", [script, "--help"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(ROOT / script), run_name="__main__")
    assert exit_.value.code == 0 and "usage: spider-" in capsys.readouterr().out


@pytest.mark.parametrize("module", sorted(PYTHON_M))
def test_python_m_paths_run_the_commands(module, monkeypatch, capsys):
    """``python -m spider_jax.demo --help`` etc., run in this process as ``__main__``."""
    _cli(PYTHON_M[module])
    monkeypatch.setattr(sys, "argv", [module, "--help"])
    with warnings.catch_warnings(), pytest.raises(SystemExit) as exit_:
        warnings.simplefilter("ignore", RuntimeWarning)  # runpy: the module was imported already, by the cli
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: spider-{PYTHON_M[module].replace('_', '-')}")


@pytest.mark.parametrize("argv", [["train.py"], ["-m", "spider_jax.demo"]], ids=["root_script", "python_m"])
def test_old_spellings_in_a_fresh_interpreter(argv):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, *argv, "--help"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.startswith("usage: spider-")


def test_package_reexports_the_public_api_lazily():
    import spider_jax
    import spider_jax.api
    import spider_jax.config
    import spider_jax.export
    import spider_jax.models.spider

    assert spider_jax.SpiderMatcher is spider_jax.api.SpiderMatcher
    assert spider_jax.MatchResult is spider_jax.api.MatchResult and spider_jax.Matches is spider_jax.api.Matches
    assert spider_jax.SpiderConfig is spider_jax.config.SpiderConfig
    assert spider_jax.SPIDER is spider_jax.models.spider.SPIDER and spider_jax.load is spider_jax.export.load
    assert set(spider_jax.__all__) == {"SpiderMatcher", "MatchResult", "Matches", "SpiderConfig", "SPIDER", "load"}
    assert set(spider_jax.__all__) <= set(dir(spider_jax))
    with pytest.raises(AttributeError, match="no_such_name"):
        spider_jax.no_such_name  # noqa: B018


def test_import_spider_jax_does_not_import_jax():
    code = "import sys, spider_jax; assert 'jax' not in sys.modules, 'jax'; spider_jax.SpiderConfig; print('ok')"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
