"""The layering is real: dawam_core ← bank ← pipeline ← dawam, no import cycles (lazy ones too), no shapely/GDAL."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("dawam_core", "bank", "pipeline", "dawam")  # each may import only those before it (and itself)
THIRD_PARTY = {
    "dawam_core": {"numpy", "scipy", "tqdm"},
    "bank": {"numpy", "torch"},
}
FORBIDDEN = {"shapely", "geopandas", "osgeo", "fiona"}  # the design card: no shapely/GDAL at run time


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in LAYERS:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            out[name] = path
    return out


def _imports(path: Path, top_level_only: bool) -> list[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    names = []
    for node in nodes:
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
            names += [f"{node.module}.{a.name}" for a in node.names]
    return names


def test_layers_import_only_downwards_and_allowed_libraries():
    bad = []
    for mod, path in _modules().items():
        layer = mod.split(".")[0]
        allowed = set(LAYERS[: LAYERS.index(layer) + 1])
        for name in _imports(path, top_level_only=False):
            top = name.split(".")[0]
            if top in FORBIDDEN:
                bad.append(f"{mod} imports {name} (not allowed at run time)")
            elif top in LAYERS and top not in allowed:
                bad.append(f"{mod} imports {name}: {layer} may import only {sorted(allowed)}")
            elif layer in THIRD_PARTY and top not in LAYERS and top not in sys.stdlib_module_names \
                    and top != "__future__" and top not in THIRD_PARTY[layer]:
                bad.append(f"{mod} imports {name}: {layer} may use only {sorted(THIRD_PARTY[layer])}")
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    mods = _modules()
    graph = {m: {n for n in (_resolve(i, mods) for i in _imports(p, top_level_only=False)) if n and n != m}
             for m, p in mods.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    """The project module an import name refers to (``a.b.c`` may be module ``a.b`` plus attribute ``c``)."""
    while name:
        if name in mods:
            return name
        name = name.rpartition(".")[0]
    return None
