"""The layout's promises (README "Layout"): each folder says where its code runs, and dependencies
point one way. Checked on the source (every ``import``, module-level or inside a function), so a
lazy import cannot hide a cycle or a layer reaching up."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("shared", "services", "training", "eval", "benchmarks", "research", "cli")
#: What each top-level package may import from the project (besides itself).
MAY_IMPORT = {
    "shared": set(),
    "services": {"shared"},
    "training": {"shared"},
    "eval": {"shared", "services"},
    "benchmarks": {"shared", "services", "eval"},
    "research": {"shared", "services", "eval"},
    "cli": {"shared", "services", "training", "eval", "benchmarks"},
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (``from a.b import c`` counts a.b.c if that is a module)."""
    files = {_module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
            for t in targets:
                # the longest prefix that is one of our modules
                parts = t.split(".")
                for i in range(len(parts), 0, -1):
                    cand = ".".join(parts[:i])
                    if cand in files:
                        if cand != name:
                            deps.add(cand)
                        break
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_there_is_no_import_cycle():
    # ``from shared import x`` also names the package; a top-level package's __init__ is no dependency
    graph = {m: deps - set(PACKAGES) for m, deps in import_graph().items()}
    assert cycles(graph) == []


def test_each_layer_imports_only_the_layers_below_it():
    bad = []
    for mod, deps in import_graph().items():
        top = mod.split(".")[0]
        for d in deps:
            dtop = d.split(".")[0]
            if dtop != top and dtop not in MAY_IMPORT[top]:
                bad.append(f"{mod} imports {d}")
    assert bad == []


def test_the_checker_sees_a_cycle_and_a_layer_reaching_up():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    graph = import_graph()
    assert "shared.wire.bus" in graph["services.runtime"]          # module-level import seen
    assert "shared.data.replay" in graph["eval.interest"]          # an import inside a function too


def test_building_the_parser_imports_no_torch_opencv_or_zenoh():
    code = ("import sys; from cli.main import build_parser; build_parser(); "
            "print(','.join(m for m in ('torch', 'cv2', 'zenoh', 'fastapi') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_every_test_is_bounded_in_time(request):
    """No test can hang the suite: pytest-timeout is installed (requirements-dev.txt) and on (pyproject)."""
    import importlib.util
    import tomllib

    root = Path(__file__).resolve().parent.parent
    opts = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert 0 < float(opts["timeout"]) <= 900
    assert importlib.util.find_spec("pytest_timeout") is not None
    assert "pytest-timeout==" in (root / "requirements-dev.txt").read_text()
    assert float(request.config.getini("timeout")) == float(opts["timeout"])  # the plugin read it


def test_every_websocket_receive_in_the_tests_is_bounded():
    """Websocket tests open their socket through ``live_socket`` (tests/test_ui_api.py), whose receives
    time out; a bare ``websocket_connect`` elsewhere would wait forever for a push that never comes."""
    here = Path(__file__).resolve()
    bare = []
    for path in sorted(here.parent.rglob("*.py")):
        if path == here:
            continue
        func = ""
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.lstrip().startswith("def "):
                func = line.split("def ", 1)[1].split("(", 1)[0]
            if "websocket_connect(" in line and not (path.name == "test_ui_api.py" and func == "live_socket"):
                bare.append(f"{path.name}:{n} (in {func or 'module'})")
    assert bare == [], bare
