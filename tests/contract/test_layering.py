"""The layering of the source tree, checked from the code itself (every .py file parsed with `ast`).

    contracts/  the wire vocabulary: imports nothing of ours but itself; stdlib, pydantic, orjson
    shared/     the pure core: of ours only shared and contracts; no asyncio, Zenoh, HTTP or CLI
    services/   the processes and their plumbing: never the `crossllm` tool
    crossllm/   the tool: the services' plumbing, never a service module
    crossllm/testing/  the test wing (hostile servers, nemeses): may import all of the above, service
                modules included; nothing of contracts/, shared/, services/ or the rest of crossllm/
                imports it, nor names it in a string (`"-m", "crossllm.testing.x"`)

Every import counts: module-level, function-local, under `if TYPE_CHECKING:` and string imports
(`importlib.import_module("x")`, `__import__("x")`). Only the cycle check leaves out imports under
`if TYPE_CHECKING:`, which never run. Each folder is its own import package: a file's path in the
tree is its module's name (`shared/robot/board.py` is `shared.robot.board`), and no link gives a
file a second name.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.helpers import REPO

PACKAGE = "crossllm"
OURS = {"crossllm", "contracts", "shared", "services"}
LAYERS = {"contracts": "contracts", "shared": "shared", "services": "services"}
TOOL_DIR = "crossllm"
OUTSIDE = {"tests": "tests", "bench": "bench"}  # checked for bare imports only

SERVICE_MODULES = tuple(
    f"services.{name}"
    for name in (
        "world",
        "robot",
        "board",
        "metrics",
        "router",
        "llm_stub",
        "local_llm",
        "ros2_bridge",
        "recorder",
    )
)
CONTRACTS_THIRD_PARTY = {"pydantic", "orjson"}
SHARED_FORBIDDEN = {"asyncio", "zenoh", "httpx", "starlette", "uvicorn", "click"}
ZENOH_HOME = "services.bus.zenoh_"  # zenoh_bus, and the raw sessions beside it (zenoh_ros, zenoh_tap)
ZENOH_ROUTER = "services.router"  # a router process: zenoh and nothing of the bus (a lean start-up)
TESTING = "crossllm.testing"  # the test wing: importable by tests, bench and the Makefile only
OLD_NAMES = ("crossllm.shared", "crossllm.services", "crossllm.contracts")  # when the folders were links


# ---------------------------------------------------------------------------------------- the checker


@dataclass(frozen=True)
class Import:
    target: str  # absolute dotted name: a module, or `pkg.name` for `from pkg import name`
    line: int
    type_only: bool  # under `if TYPE_CHECKING:`
    bare_from: str | None = None  # for `from pkg import name`: `pkg` (the target may be an attribute)


@dataclass(frozen=True)
class Source:
    module: str
    path: Path
    is_package: bool

    @property
    def rel(self) -> str:
        return self.path.relative_to(REPO).as_posix()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _resolve_relative(module: str, is_package: bool, level: int, name: str | None) -> str:
    parts = module.split(".") if is_package else module.split(".")[:-1]
    base = parts[: len(parts) - (level - 1)] if level > 1 else parts
    return ".".join([*base, name] if name else base)


def imports_of(tree: ast.AST, module: str = "m", is_package: bool = False) -> list[Import]:
    """Every import in the tree, wherever it stands, with relative imports made absolute."""
    type_only_nodes: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                type_only_nodes.update(id(n) for n in ast.walk(child))
    found: list[Import] = []
    for node in ast.walk(tree):
        type_only = id(node) in type_only_nodes
        if isinstance(node, ast.Import):
            found += [Import(alias.name, node.lineno, type_only) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = _resolve_relative(module, is_package, node.level, node.module)
            for alias in node.names:
                target = base if alias.name == "*" else f"{base}.{alias.name}"
                found.append(Import(target, node.lineno, type_only, bare_from=base))
        elif isinstance(node, ast.Call) and node.args:
            func, first = node.func, node.args[0]
            name = getattr(func, "attr", getattr(func, "id", ""))  # importlib.import_module / import_module
            if name in {"import_module", "__import__"} and isinstance(first, ast.Constant):
                target = first.value
                if not isinstance(target, str):
                    continue
                if target.startswith("."):
                    level = len(target) - len(target.lstrip("."))
                    target = _resolve_relative(module, is_package, level, target.lstrip(".") or None)
                found.append(Import(target, node.lineno, type_only))
    return found


def _python_files(root: Path) -> Iterator[Path]:
    """The .py files below root."""
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        yield from (here / f for f in sorted(filenames) if f.endswith(".py"))


def _sources(folder: str, package: str) -> list[Source]:
    root = REPO / folder
    out = []
    for path in _python_files(root):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts.pop()
        out.append(Source(".".join([package, *parts]), path, is_package))
    return out


LAYER_SOURCES: dict[str, list[Source]] = {folder: _sources(folder, pkg) for folder, pkg in LAYERS.items()}
TOOL_SOURCES = _sources(TOOL_DIR, PACKAGE)
PROJECT_SOURCES = [s for sources in LAYER_SOURCES.values() for s in sources] + TOOL_SOURCES
PROJECT_MODULES = {s.module for s in PROJECT_SOURCES}
TOOL_MODULES = {s.module for s in TOOL_SOURCES} - {PACKAGE}
PRODUCT_SOURCES = [
    s for s in PROJECT_SOURCES if s.module != TESTING and not s.module.startswith(TESTING + ".")
]
ALL_SOURCES = PROJECT_SOURCES + [s for folder, pkg in OUTSIDE.items() for s in _sources(folder, pkg)]


def _parsed(source: Source) -> list[Import]:
    tree = ast.parse(source.path.read_text(encoding="utf-8"), filename=str(source.path))
    return imports_of(tree, source.module, source.is_package)


IMPORTS: dict[Source, list[Import]] = {source: _parsed(source) for source in ALL_SOURCES}


def module_names_in_strings(tree: ast.AST, package: str) -> list[tuple[int, str]]:
    """(line, text) of every string constant that is a dotted module name within `package`
    (`"crossllm.testing.hostile_server"` in `[sys.executable, "-m", ...]`, say)."""
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and (node.value == package or node.value.startswith(package + "."))
        and all(part.isidentifier() for part in node.value.split("."))
    ]


def module_of(imp: Import, modules: set[str]) -> str:
    """The module an import loads: `from pkg import sub` is pkg.sub when that is a module, else pkg."""
    if imp.target in modules:
        return imp.target
    if imp.bare_from is not None:
        return imp.bare_from
    parts = imp.target.split(".")
    for end in range(len(parts) - 1, 0, -1):  # `import a.b.c` of something unknown: its longest known part
        if ".".join(parts[:end]) in modules:
            return ".".join(parts[:end])
    return imp.target


def _within(name: str, prefixes: Iterable[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _top(name: str) -> str:
    return name.split(".")[0]


def _violations(sources: Iterable[Source], bad: Callable[[Source, str], bool]) -> list[str]:
    """`file:line: imports X` for every import of the sources that `bad(source, module)` rejects."""
    out: dict[str, None] = {}  # ordered, and `from m import a, b` is one line
    for source in sources:
        for imp in IMPORTS[source]:
            module = module_of(imp, PROJECT_MODULES)
            if bad(source, module):
                out[f"{source.rel}:{imp.line}: imports {module}"] = None
    return list(out)


def _report(rule: str, lines: list[str], count: int | None = None) -> str:
    return f"{rule} ({len(lines) if count is None else count}):\n  " + "\n  ".join(lines)


def strongly_connected(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components, iterative; those of more than one module, sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found)


# ---------------------------------------------------------------------------------------- the rules


def test_every_layer_has_files() -> None:
    for folder, sources in LAYER_SOURCES.items():
        assert len(sources) > 3, folder
    assert {"crossllm.cli", "crossllm.launch.launcher"} <= TOOL_MODULES


def test_no_symlink_in_the_repository() -> None:
    tracked = subprocess.run(
        ["git", "-C", str(REPO), "ls-files", "-s"], check=True, capture_output=True, text=True
    ).stdout
    links = [line.split("\t", 1)[1] for line in tracked.splitlines() if line.startswith("120000 ")]
    assert not links, f"symlinks in the repository: {links}"
    on_disk = [
        str(Path(d, n).relative_to(REPO))
        for folder in [*LAYERS, TOOL_DIR]
        for d, dirs, files in os.walk(REPO / folder)
        for n in dirs + files
        if Path(d, n).is_symlink()
    ]
    assert not on_disk, f"symlinks in the package folders: {on_disk}"


def test_contracts_import_only_themselves_the_stdlib_pydantic_and_orjson() -> None:
    def bad(source: Source, module: str) -> bool:
        if _top(module) in OURS:
            return not _within(module, ["contracts"])
        return _top(module) not in sys.stdlib_module_names | CONTRACTS_THIRD_PARTY

    violations = _violations(LAYER_SOURCES["contracts"], bad)
    assert not violations, _report(
        "contracts import more than the stdlib, pydantic, orjson, themselves", violations
    )


def test_shared_imports_only_shared_and_contracts_and_no_io_framework() -> None:
    def bad(source: Source, module: str) -> bool:
        if _top(module) in OURS:
            return not _within(module, ["shared", "contracts"])
        return _top(module) in SHARED_FORBIDDEN

    violations = _violations(LAYER_SOURCES["shared"], bad)
    assert not violations, _report("shared imports outside the pure core", violations)


def test_only_the_zenoh_bus_imports_zenoh() -> None:
    def outside(s: Source, m: str) -> bool:
        return _top(m) == "zenoh" and not s.module.startswith(ZENOH_HOME) and s.module != ZENOH_ROUTER

    violations = _violations(PROJECT_SOURCES, outside)
    assert not violations, _report(f"zenoh imported outside {ZENOH_HOME}* and {ZENOH_ROUTER}", violations)


def test_the_router_process_imports_only_what_it_needs() -> None:
    """`python -m services.router` starts every run (the launcher waits for it): zenoh, click and
    the heartbeat, not the contract models, the core, numpy or the bus (~0.4 s of imports)."""
    probe = ("import sys, services.router; print(' '.join(sorted(m for m in sys.modules "
             "if m.split('.')[0] in ('contracts', 'shared', 'pydantic', 'numpy', 'httpx') "
             "or m.startswith(('services.bus', 'services.runtime')))))")  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == [], f"services.router imports {proc.stdout.strip()}"


def test_services_never_import_the_tool() -> None:
    violations = _violations(LAYER_SOURCES["services"], lambda s, m: _within(m, TOOL_MODULES))
    assert not violations, _report("services import the crossllm tool", violations)


def test_the_tool_imports_services_plumbing_but_no_service() -> None:
    tool = [s for s in TOOL_SOURCES if s in PRODUCT_SOURCES]  # the test wing may run a service's code
    violations = _violations(tool, lambda s, m: _within(m, SERVICE_MODULES))
    assert not violations, _report("the tool imports a service module", violations)


def test_the_product_never_imports_the_test_wing() -> None:
    violations = _violations(PRODUCT_SOURCES, lambda s, m: _within(m, [TESTING]))
    for source in PRODUCT_SOURCES:
        tree = ast.parse(source.path.read_text(encoding="utf-8"), filename=str(source.path))
        violations += [
            f"{source.rel}:{line}: names {text}" for line, text in module_names_in_strings(tree, TESTING)
        ]
    assert len(PRODUCT_SOURCES) < len(PROJECT_SOURCES), "no module of the test wing found"
    assert not violations, _report(f"the product imports (or runs) {TESTING}", violations)


def test_nothing_imports_the_layers_by_their_old_linked_names() -> None:
    violations = [
        f"{source.rel}:{imp.line}: imports {imp.target}"
        for source in ALL_SOURCES
        for imp in IMPORTS[source]
        if _within(imp.target, OLD_NAMES)
    ]
    assert not violations, _report(
        "imports of crossllm.<layer> (the layers are top-level packages)", violations
    )


def test_no_import_cycles_counting_function_local_imports() -> None:
    graph: dict[str, set[str]] = {module: set() for module in PROJECT_MODULES}
    where: dict[tuple[str, str], str] = {}
    for source in PROJECT_SOURCES:
        for imp in IMPORTS[source]:
            target = module_of(imp, PROJECT_MODULES)
            if imp.type_only or target not in PROJECT_MODULES or target == source.module:
                continue
            graph[source.module].add(target)
            where.setdefault((source.module, target), f"{source.rel}:{imp.line}")
    cycles = strongly_connected(graph)
    lines = []
    for members in cycles:
        lines.append(" <-> ".join(members))
        lines += [
            f"    {where[(a, b)]}: {a} -> {b}" for a in members for b in sorted(graph[a]) if b in members
        ]
    assert not cycles, _report("import cycles (the modules of each, then its imports)", lines, len(cycles))


# ---------------------------------------------------------------------------------------- the checker itself

SAMPLE = """
import os
from typing import TYPE_CHECKING
from . import sibling
from ..up import thing

if TYPE_CHECKING:
    from shared.config import ExperimentConfig

def late():
    import zenoh
    from services import world
    return importlib.import_module("crossllm.cli"), __import__("shared.wire")
"""


def test_the_checker_sees_every_kind_of_import() -> None:
    found = {(imp.target, imp.type_only) for imp in imports_of(ast.parse(SAMPLE), "services.bus.x")}
    assert found == {
        ("os", False),
        ("typing.TYPE_CHECKING", False),
        ("services.bus.sibling", False),
        ("services.up.thing", False),
        ("shared.config.ExperimentConfig", True),
        ("zenoh", False),  # function-local
        ("services.world", False),
        ("crossllm.cli", False),  # importlib.import_module("...")
        ("shared.wire", False),  # __import__("...")
    }
    code = 'run([sys.executable, "-m", "crossllm.testing.x"]); doc = "crossllm.testing is apart."'
    assert module_names_in_strings(ast.parse(code), "crossllm.testing") == [(1, "crossllm.testing.x")]
    in_package = {imp.target for imp in imports_of(ast.parse("from . import a"), "p.q", is_package=True)}
    assert in_package == {"p.q.a"}


def test_from_package_import_resolves_to_a_submodule_or_the_package() -> None:
    modules = {"p", "p.sub"}
    sub, name = imports_of(ast.parse("from p import sub, name"))
    assert (module_of(sub, modules), module_of(name, modules)) == ("p.sub", "p")
    (deep,) = imports_of(ast.parse("import p.sub.missing"))
    assert module_of(deep, modules) == "p.sub"


@pytest.mark.parametrize(
    ("graph", "cycles"),
    [
        ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
        ({"a": {"b"}, "b": {"a"}, "c": {"a"}}, [["a", "b"]]),
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"e"}, "e": {"d"}}, [["a", "b", "c"], ["d", "e"]]),
    ],
)
def test_strongly_connected_components(graph: dict[str, set[str]], cycles: list[list[str]]) -> None:
    assert strongly_connected(graph) == cycles
