"""The floor plan: the library below, the app on top, no import cycles (ARCHITECTURE.md).

The import graph is read from the source (every ``import`` and ``from ... import``, at any
depth), so an import hidden inside a function counts like any other.
"""

import ast
import itertools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "facejax"


def _modules() -> dict[str, Path]:
    mods = {}
    for p in PACKAGE.rglob("*.py"):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(path: Path, module: str | None = None):
    """``(target module, line, inside a function)`` for every facejax import in ``path``."""
    tree = ast.parse(path.read_text())
    parents = {c: n for n in ast.walk(tree) for c in ast.iter_child_nodes(n)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative imports: none in facejax, but resolve them anyway
                pkg = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        q, in_function = node, False
        while q in parents:
            q = parents[q]
            in_function |= isinstance(q, ast.FunctionDef | ast.AsyncFunctionDef)
        for name in names:
            if name.split(".")[0] == "facejax":
                target = _resolve(name)
                if target is not None and target != module:
                    yield target, node.lineno, in_function


def _graph() -> dict[str, set[str]]:
    return {m: {t for t, _, _ in _imports(p, m)} for m, p in MODULES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = itertools.count()

    def visit(v):
        index[v] = low[v] = next(counter)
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_cycles():
    assert _cycles(_graph()) == []


def test_nothing_outside_the_app_imports_the_app():
    bad = [(m, t) for m, targets in _graph().items() for t in targets
           if t.startswith("facejax.app") and not m.startswith("facejax.app")]
    assert bad == []


def test_notebooks_and_experiments_do_not_import_the_app():
    bad = []
    for folder in ("notebooks", "experiments"):
        for p in (ROOT / folder).rglob("*.py"):
            bad += [(str(p.relative_to(ROOT)), t) for t, _, _ in _imports(p)
                    if t.startswith("facejax.app")]
    assert bad == []


def test_imports_inside_functions_say_why():
    """A facejax import inside a function only where it keeps a heavy module out of a light
    one, with a comment on its line saying so (never to dodge a cycle)."""
    bad = []
    for m, p in MODULES.items():
        lines = p.read_text().splitlines()
        for target, line, in_function in _imports(p, m):
            if in_function and "#" not in lines[line - 1]:
                bad.append(f"{p.relative_to(ROOT)}:{line} imports {target}")
    assert bad == []


def test_the_simulation_does_not_import_the_renderer_the_cli_or_opencv():
    sim = [m for m in MODULES if m.startswith(("facejax.face", "facejax.tissue",
                                                "facejax.muscles", "facejax.neck"))]
    for m in sim:
        targets = {t for t, _, _ in _imports(MODULES[m], m)}
        assert not {t for t in targets if t.startswith(("facejax.render", "facejax.app"))}, m
        assert "import cv2" not in MODULES[m].read_text(), m


def test_importing_facejax_is_cheap():
    import subprocess
    import sys

    code = ("import sys, facejax; assert 'jax' not in sys.modules; "
            "facejax.generic_face; assert 'facejax.mesh' in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_the_public_api_resolves():
    import facejax

    missing = [n for n in facejax.__all__ if not hasattr(facejax, n)]
    assert missing == []
