"""The layering of src/hmapjax (DESIGN.md, docs/usage.md "Layout"): every import between the
package's parts, function-level ones included, goes downward. Read from the source with
ast (nothing imported), so a new upward import fails here, naming the module and the line."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "hmapjax"

LAYERS = [("geometry", "scales"), ("metrics",), ("bop",), ("synth",), ("data",),
          ("models", "ckpt"), ("runs", "viz"), ("pipeline",), ("zoo",), ("train",), ("cli",)]
RANK = {part: i for i, parts in enumerate(LAYERS) for part in parts}


def _part(module: str) -> str | None:
    """hmapjax.pipeline.backend -> 'pipeline'; hmapjax.runs -> 'runs'; hmapjax -> None."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "hmapjax" else None


def _imports(path: Path):
    """(line, imported module) of every import of hmapjax in `path`."""
    rel = path.relative_to(SRC.parent).with_suffix("")
    package = list(rel.parts[:-1])
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield node.lineno, mod
            for a in node.names:  # `from hmapjax import bop` imports the part bop
                if mod == "hmapjax":
                    yield node.lineno, f"hmapjax.{a.name}"


def import_graph() -> dict:
    """{(from part, to part): [where, ...]} over src/hmapjax."""
    edges: dict = {}
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC)
        src = rel.parts[0].removesuffix(".py")
        if src == "__init__":
            continue  # the package's own __init__ re-exports geometry and metrics
        for line, mod in _imports(path):
            dst = _part(mod)
            if dst is not None and dst != src:
                edges.setdefault((src, dst), []).append(f"{rel}:{line} imports {mod}")
    return edges


def test_every_part_has_a_layer():
    parts = {p.name.removesuffix(".py") for p in SRC.iterdir()
             if (p.suffix == ".py" or p.is_dir()) and p.name not in ("__init__.py",
                                                                      "__pycache__")}
    assert parts == set(RANK), f"give {sorted(parts - set(RANK))} a layer in LAYERS"


def test_imports_only_go_downward():
    graph = import_graph()
    upward = [w for (a, b), where in sorted(graph.items()) if RANK[b] >= RANK[a] for w in where]
    assert not upward, "upward or sideways imports:\n" + "\n".join(upward)
    # the edges the redesign removed stay removed
    assert ("pipeline", "train") not in graph and ("synth", "data") not in graph
    assert ("runs", "train") not in graph and ("runs", "pipeline") not in graph
