"""The package's floors (docs/ARCHITECTURE.md), checked from the source: every import in ``spider_jax/``
(function-level ones included) runs downward, no product module imports ``spider_jax.testing``, the longest
chain of package imports stays within 9 floors, and no function grows past ~8 parameters or ~80 lines
without a reason written beside it (a ``# size: ...`` comment on the line above its ``def``)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "spider_jax"

# docs/ARCHITECTURE.md's table: the unit (a top-level module or subpackage of spider_jax) -> its floor.
FLOORS = {
    "io": 1, "ops": 1, "config": 1, "mesh": 1, "preprocess": 1, "distributed": 1,
    "geometry": 2,
    "models": 3, "matching": 3, "data": 3,
    "checkpoint": 4, "inference": 4,
    "api": 5, "convert": 5, "train": 5,
    "matchers": 6, "fixtures": 6, "configs": 6,
    "eval": 7, "sfm": 7, "parity": 7, "aot": 7, "bench": 7, "demo": 7, "export": 7,
    "testing": 8, "cli": 8,
}  # fmt: skip
MAX_FLOORS = 9
MAX_PARAMS, MAX_LINES = 8, 80


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(module: str, path: Path) -> set[str]:
    """The spider_jax modules that ``module`` imports (a ``from pkg import name`` of a submodule counts as
    that submodule)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name.startswith("spider_jax") and name != module:
                found.add(name)
    return found


IMPORTS = {m: _imports(m, p) for m, p in MODULES.items()}


def test_every_unit_has_a_floor():
    units = {_unit(m) for m in MODULES} - {""}
    assert not units - set(FLOORS), f"units without a floor in docs/ARCHITECTURE.md: {sorted(units - set(FLOORS))}"


def test_every_import_runs_downward():
    upward = []
    for module, targets in IMPORTS.items():
        src = _unit(module)
        for target in targets:
            dst = _unit(target)
            if src and dst and src != dst and FLOORS.get(dst, 0) >= FLOORS.get(src, 0):
                upward.append(f"{module} (floor {FLOORS.get(src)}) -> {target} (floor {FLOORS.get(dst)})")
    assert not upward, "imports that do not run downward:\n" + "\n".join(sorted(upward))


def test_no_product_module_imports_testing():
    bad = [f"{m} -> {t}" for m, ts in IMPORTS.items() for t in ts if _unit(t) == "testing" and _unit(m) != "testing"]
    assert not bad, bad


def test_longest_chain_of_package_imports():
    deps: dict[str, set[str]] = {}
    for module, targets in IMPORTS.items():
        src = _unit(module)
        if src:
            deps.setdefault(src, set()).update(u for t in targets if (u := _unit(t)) and u != src)

    @functools.cache
    def chain(unit: str, seen: frozenset = frozenset()) -> tuple[str, ...]:
        assert unit not in seen, f"import cycle through {sorted(seen | {unit})}"
        below = [chain(d, seen | {unit}) for d in sorted(deps.get(unit, ()))]
        return (unit, *max(below, key=len, default=()))

    longest = max((chain(u) for u in deps), key=len)
    print("longest chain:", " -> ".join(longest))
    assert len(longest) <= MAX_FLOORS, " -> ".join(longest)


def _size_comment(lines: list[str], node: ast.AST) -> bool:
    first = min([node.lineno] + [d.lineno for d in node.decorator_list])
    return "# size:" in lines[first - 2] if first >= 2 else False


def test_no_unit_too_big_to_hold_in_mind():
    big = []
    for module, path in MODULES.items():
        text = path.read_text()
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            a = node.args
            params = [x for x in a.posonlyargs + a.args + a.kwonlyargs if x.arg not in ("self", "cls")]
            length = node.end_lineno - node.lineno + 1
            if (len(params) > MAX_PARAMS or length > MAX_LINES) and not _size_comment(lines, node):
                big.append(f"{module}.{node.name}: {len(params)} parameters, {length} lines")
    assert not big, "add a '# size: <reason>' comment above the def, or split:\n" + "\n".join(big)


@pytest.mark.parametrize("module", ["spider_jax.api", "spider_jax.eval", "spider_jax.sfm.pipeline"])
def test_the_checker_sees_imports(module):
    # the checker can fail: these modules import other floors
    assert IMPORTS[module], module
