"""The package's layers import only downwards, with no cycles (issue #16).

The import graph is read from the sources (every ``import`` statement,
including those inside functions), so it holds for every code path, not just
the ones a test happens to import.
"""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "mcube"

#: Lowest first. A module may import its own layer and the ones before it.
LAYERS = [
    ("base", ["mcube", "mcube.errors", "mcube.model", "mcube.progress", "mcube.options", "mcube.presets",
              "mcube.native"]),
    ("io", ["mcube.io"]),
    ("mesh", ["mcube.mesh"]),
    ("stages", ["mcube.stages"]),
    ("labels", ["mcube.labels"]),
    ("pipeline", ["mcube.pipeline"]),
    ("jobs", ["mcube.job", "mcube.contours", "mcube.info"]),
    ("render", ["mcube.render"]),
    ("batch", ["mcube.batch"]),
    ("cli", ["mcube.summary", "mcube.checkcmd", "mcube.serve", "mcube.cli", "mcube.__main__"]),
]


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in SRC.rglob("*.py")}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t.startswith("mcube") and t != name:
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {name: _imports(name, path, known) for name, path in mods.items()}


def _layer(module: str) -> int:
    best, depth = None, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > depth and not (p == "mcube" and module != p):
                best, depth = i, len(p)
    assert best is not None, f"{module} belongs to no layer: add it to LAYERS in {__file__}"
    return best


def test_every_module_has_a_layer_and_imports_only_downwards():
    wrong = []
    for mod, deps in sorted(_graph().items()):
        for dep in sorted(deps):
            if dep == "mcube":
                continue  # the package's lazy attribute table (only __version__ is imported from it)
            if _layer(dep) > _layer(mod):
                wrong.append(f"{mod} ({LAYERS[_layer(mod)][0]}) imports {dep} ({LAYERS[_layer(dep)][0]})")
    assert not wrong, "upward imports:\n" + "\n".join(wrong)


def test_no_import_cycles():
    graph = _graph()
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_modules_stay_small():
    """One job per module: none over ~600 lines, lookup tables aside."""
    tables = {"mcube.stages.mc_tables"}
    big = {name: n for name, p in _modules().items()
           if name not in tables and (n := len(p.read_text(encoding="utf-8").splitlines())) > 650}
    assert not big, f"modules over 650 lines: {big}"
