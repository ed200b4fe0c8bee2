"""The package's floors (docs/ARCHITECTURE.md), checked from the source: every import in ``spider_jax/``
(function-level ones included) runs downward, no product module imports ``spider_jax.testing``, the longest
chain of package imports stays within 9 floors, no two modules import each other (directly or round a longer
circle, inside a unit too), and no function grows past ~8 parameters or ~80 lines without a reason written
beside it (a ``# size: ...`` comment on the line above its ``def``). The tooling folder ``bench/`` gets the
same size gate and circle check, and no module of ``spider_jax/`` imports it."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "spider_jax"
BENCH = ROOT.parent / "bench"

# docs/ARCHITECTURE.md's table: the unit (a top-level module or subpackage of spider_jax) -> its floor.
FLOORS = {
    "io": 1, "ops": 1, "config": 1, "mesh": 1, "preprocess": 1, "distributed": 1,
    "geometry": 2,
    "models": 3, "matching": 3, "data": 3,
    "checkpoint": 4, "inference": 4,
    "api": 5, "convert": 5, "train": 5,
    "matchers": 6, "fixtures": 6, "configs": 6,
    "eval": 7, "sfm": 7, "parity": 7, "aot": 7, "bench": 7, "demo": 7, "export": 7,
    "testing": 8, "app": 8,
    "cli": 9,
}  # fmt: skip
MAX_FLOORS = 9
MAX_PARAMS, MAX_LINES = 8, 80


def _modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for path in root.rglob("*.py"):
        parts = path.relative_to(root.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(module: str, path: Path, modules: dict[str, Path] = MODULES) -> set[str]:
    """The spider_jax modules (of ``modules``) that ``module`` imports (a ``from pkg import name`` of a
    submodule counts as that submodule)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    tree = ast.parse(path.read_text())
    in_script_guard = {id(n) for guard in tree.body if _is_script_guard(guard) for n in ast.walk(guard)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if id(node) in in_script_guard and name.startswith("spider_jax.cli"):
                continue  # ``python -m MODULE`` runs its command: the script, not the library, imports the CLI
            if name.startswith("spider_jax") and name != module:
                found.add(name)
    return found


def _is_script_guard(node) -> bool:
    """``if __name__ == "__main__":`` at a module's top level."""
    test = getattr(node, "test", None) if isinstance(node, ast.If) else None
    return (isinstance(test, ast.Compare) and isinstance(test.left, ast.Name) and test.left.id == "__name__"
            and len(test.comparators) == 1 and getattr(test.comparators[0], "value", None) == "__main__")  # fmt: skip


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


def _too_big(modules: dict[str, Path]) -> list[str]:
    """Functions of ``modules`` past ``MAX_PARAMS`` parameters or ``MAX_LINES`` lines with no ``# size:`` reason."""
    big = []
    for module, path in modules.items():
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
    return big


def test_no_unit_too_big_to_hold_in_mind():
    big = _too_big(MODULES)
    assert not big, "add a '# size: <reason>' comment above the def, or split:\n" + "\n".join(big)


@pytest.mark.parametrize("module", ["spider_jax.api", "spider_jax.eval", "spider_jax.sfm.pipeline"])
def test_the_checker_sees_imports(module):
    # the checker can fail: these modules import other floors
    assert IMPORTS[module], module


# ---- Circles: no module imports another that (through any chain) imports it back


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle ``[a, b, ..., a]`` per strongly connected group of more than one module of ``graph``
    (module -> the modules it imports), Tarjan's algorithm; ``[]`` when the imports run one way."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return [_circle_through(graph, group) for group in sorted(groups)]


def _circle_through(graph: dict[str, set[str]], group: list[str]) -> list[str]:
    """A shortest circle from ``group[0]`` back to it, inside ``group`` (breadth first)."""
    start, members = group[0], set(group)
    paths = {start: [start]}
    queue = [start]
    while queue:
        node = queue.pop(0)
        for nxt in sorted(graph.get(node, ())):
            if nxt == start:
                return paths[node] + [start]
            if nxt in members and nxt not in paths:
                paths[nxt] = paths[node] + [nxt]
                queue.append(nxt)
    raise AssertionError(f"no circle through {group}")  # a strongly connected group always has one


def _report(cycles: list[list[str]]) -> str:
    return "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_import_circles_in_the_package():
    """Function-level imports included: a circle closed inside a function still ties the two modules."""
    cycles = find_cycles(IMPORTS)
    assert not cycles, _report(cycles)


def test_the_circle_finder_finds_planted_circles():
    # two modules of one unit importing each other, and a longer circle beside a one-way chain
    graph = {"p.train.trainer": {"p.train.resume"}, "p.train.resume": {"p.train.trainer", "p.io"}, "p.io": set()}
    assert find_cycles(graph) == [["p.train.resume", "p.train.trainer", "p.train.resume"]]
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"f"}, "f": set()}
    assert find_cycles(graph) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    assert len(find_cycles({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c"}})) == 2


def test_the_import_reader_sees_a_function_level_circle(tmp_path):
    pkg = tmp_path / "spider_jax" / "train"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "trainer.py").write_text("from spider_jax.train.resume import restore\n")
    (pkg / "resume.py").write_text("def restore():\n    from spider_jax.train import trainer\n")
    modules = _modules(tmp_path / "spider_jax")
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    assert find_cycles(graph) == [["spider_jax.train.resume", "spider_jax.train.trainer", "spider_jax.train.resume"]]


# ---- bench/: tooling beside the package, held to the same size and circle rules


BENCH_MODULES = _modules(BENCH)
# bench scripts import each other by the plain name of a file they put on sys.path (``import official_shims``)
BENCH_STEMS = {p.stem: m for m, p in BENCH_MODULES.items() if list(BENCH.rglob(p.name)) == [p]}


def _bench_imports(path: Path) -> set[str]:
    """The bench modules that the bench file ``path`` imports: by dotted name (``bench.record_rows``) or by
    the plain name of a bench file that is the only one of its name."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name in BENCH_MODULES:
                found.add(name)
            elif name in BENCH_STEMS:
                found.add(BENCH_STEMS[name])
    return found


def test_bench_functions_are_not_too_big():
    big = _too_big(BENCH_MODULES)
    assert not big, "add a '# size: <reason>' comment above the def, or split:\n" + "\n".join(big)


def test_no_package_module_imports_bench():
    bad = []
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            bad += [f"{module} -> {n}" for n in names if n == "bench" or n.startswith("bench.")]
    assert not bad, bad


def test_no_import_circles_among_bench_modules():
    graph = {m: _bench_imports(p) - {m} for m, p in BENCH_MODULES.items()}
    assert any(graph.values()), "the bench import reader sees no import at all"  # it can fail
    cycles = find_cycles(graph)
    assert not cycles, _report(cycles)


def test_script_guard_may_import_only_its_command(tmp_path):
    """Inside ``if __name__ == "__main__":`` an import of ``spider_jax.cli`` is the script's, not the library's;
    the same import outside the guard, or any other import inside it, still counts."""
    path = tmp_path / "mod.py"
    path.write_text(
        "from spider_jax.cli.export import build_parser\n"
        "if __name__ == '__main__':\n"
        "    from spider_jax.cli.aot import main\n"
        "    from spider_jax import testing\n"
    )
    modules = {"spider_jax.cli.export": path, "spider_jax.cli.aot": path, "spider_jax.testing": path}
    assert _imports("spider_jax.demo", path, modules) == {"spider_jax.cli.export", "spider_jax.testing"}
