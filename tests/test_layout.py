"""The package's layout: every import points down the stage order, and there is no circle."""

import ast
import os

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(REPO, "stereodiff_jax")
# The stages, bottom first (stereodiff_jax/__init__.py lists them): a module may import its
# own stage and the ones below it, never one above.
STAGES = ("runtime", "data", "depth", "diffusion", "models", "config", "inference",
          "evaluation", "train", "export", "cli")


def _modules() -> dict:
    out = {}
    for root, _, files in os.walk(PACKAGE):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(root, f), REPO)[:-3].split(os.sep)
                name = ".".join(rel[:-1] if rel[-1] == "__init__" else rel)
                out[name] = os.path.join(root, f)
    return out


def _imports(path: str, modules: dict) -> set:
    """The package modules a file imports, at its top level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(open(path).read())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        for n in names:
            while n not in modules and "." in n:
                n = n.rsplit(".", 1)[0]
            if n in modules and n.startswith("stereodiff_jax."):
                found.add(n)
    return found


def _stage(name: str) -> int:
    return STAGES.index(name.split(".")[1])


def test_imports_point_down_the_stages_and_form_no_circle():
    modules = _modules()
    assert {n.split(".")[1] for n in modules if n.count(".") >= 1} <= set(STAGES), \
        "a top-level module or folder outside the stage list"
    graph = {m: _imports(p, modules) - {m} for m, p in modules.items()}
    assert not graph["stereodiff_jax"], "the package's __init__ imports nothing"
    upward = [f"{m} -> {d}" for m, deps in graph.items() if m != "stereodiff_jax"
              for d in deps if _stage(d) > _stage(m)]
    assert not upward, upward
    # no circle, also within a stage: a depth-first search finds no back edge
    state = {}

    def visit(m, path):
        state[m] = "open"
        for d in sorted(graph[m]):
            assert state.get(d) != "open", " -> ".join(path + [m, d])
            if d not in state:
                visit(d, path + [m])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
