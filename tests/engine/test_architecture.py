"""The import graph of the packages: no cycle anywhere, and the layers import only downwards.

Imports are read from the source (``ast``), including those inside functions, so a lazy
import cannot hide a cycle. A module's imports are the modules it names; ``from pkg import
name`` counts as importing ``pkg.name`` when that is a module, else ``pkg``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SOURCE_ROOTS = {
    "posecast": ROOT / "server" / "posecast",
    "posecast_protocol": ROOT / "protocol" / "posecast_protocol",
    "posecast_client": ROOT / "clients" / "python" / "posecast_client",
}

#: Engine wings in import order: each may import itself and the wings before it.
ENGINE_ORDER = ["core", "database", "idle", "face", "simulation", "gesture"]
#: Standard-library modules the engine may not use: it does no I/O, has no clock and no
#: event loop, and takes its configuration as parameters (no environment).
ENGINE_FORBIDDEN_STDLIB = {
    "os", "pathlib", "io", "socket", "asyncio", "time", "datetime", "subprocess", "json",
    "tomllib", "shutil", "tempfile", "logging", "selectors", "urllib", "http",
}  # fmt: skip


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for top, root in SOURCE_ROOTS.items():
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = [top, *rel.parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join([*base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            for a in node.names:
                sub = f"{mod}.{a.name}"
                found.add(sub if sub in MODULES else mod)
    return found


GRAPH = {name: {m for m in _imports(name, path) if m in MODULES} for name, path in MODULES.items()}
EXTERNAL = {name: _imports(name, path) for name, path in MODULES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), or self-loops."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph[v]:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_there_is_no_import_cycle() -> None:
    # Only written imports count: the implicit run of a parent package's ``__init__`` when a
    # submodule is imported is not an edge.
    assert _cycles(GRAPH) == []


def test_the_cycle_check_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"a"}}) == [["a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def _wing(module: str) -> str | None:
    parts = module.split(".")
    if parts[:2] != ["posecast", "engine"] or len(parts) < 3:
        return None
    return parts[2]


def test_the_engine_wings_exist() -> None:
    for wing in ("core", "database", "idle", "face", "gesture"):
        assert f"posecast.engine.{wing}" in MODULES, wing
    assert "posecast.engine.simulation" in MODULES
    assert "posecast.engine.idle.kernels.types" in MODULES
    assert "posecast.engine.idle.kernels.reference" in MODULES
    assert "posecast.engine.idle.kernels.compiled" in MODULES


@pytest.mark.parametrize("module", sorted(m for m in MODULES if _wing(m) in ENGINE_ORDER))
def test_engine_wings_import_only_downwards(module: str) -> None:
    wing = _wing(module)
    assert wing is not None
    allowed = set(ENGINE_ORDER[: ENGINE_ORDER.index(wing) + 1])
    bad = sorted(
        m for m in GRAPH[module]
        if m.startswith("posecast") and (_wing(m) not in allowed and m != "posecast.engine")
    )  # fmt: skip
    assert bad == [], f"{module} ({wing}) imports {bad}; allowed wings: {sorted(allowed)}"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("posecast.engine")))
def test_the_engine_is_pure(module: str) -> None:
    top = {m.split(".")[0] for m in EXTERNAL[module]}
    assert not (top & ENGINE_FORBIDDEN_STDLIB), f"{module} imports {top & ENGINE_FORBIDDEN_STDLIB}"
    assert not {
        m
        for m in EXTERNAL[module]
        if m.startswith(("posecast.formats", "posecast.service", "posecast.commands", "posecast_"))
    }


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("posecast.formats")))
def test_formats_do_not_import_the_service(module: str) -> None:
    assert not {m for m in GRAPH[module] if m.startswith(("posecast.service", "posecast.commands"))}


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("posecast_protocol")))
def test_the_protocol_is_independent(module: str) -> None:
    assert not {m for m in EXTERNAL[module] if m.startswith("posecast.") or m == "posecast"}


@pytest.mark.parametrize(
    "module", sorted(m for m in MODULES if not m.startswith(("posecast.service", "posecast.cli",
                                                            "posecast.commands")))
)  # fmt: skip
def test_only_the_service_uses_the_web_stack(module: str) -> None:
    web = {"fastapi", "uvicorn", "starlette", "asyncio"}
    if module.startswith("posecast_client"):
        return  # the client library is asynchronous by design
    top = {m.split(".")[0] for m in EXTERNAL[module]}
    assert not (top & web), f"{module} imports {top & web}"
