"""Layering: every module imports, no import cycle, and no module imports one from a higher layer.

The layer order is the one ARCHITECTURE.md draws (lowest first); an entry names a top-level module or package, and
every module of a package sits in its package's layer. Imports inside functions count too.
"""

import ast
import importlib
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "stitch_jax"
LAYERS = (
    ("_lazy", "keys", "checks", "paths", "progress", "dict_config", "checkpoint", "sharding", "devices", "metrics"),
    ("data",),
    ("diffusion",),
    ("policies",),
    ("envs",),
    ("training",),
    ("reward",),
    ("estimators",),
    ("suites",),
    ("figures", "toy_figures"),
    ("runner",),
    ("demo", "rank", "cli", "__main__"),
)
LAYER_OF = {name: i for i, names in enumerate(LAYERS) for name in names}


def module_names() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def imports_of(module: str) -> set[str]:
    """The stitch_jax modules `module` imports anywhere in its source (absolute imports only)."""
    rel = pathlib.Path(*module.split("."))
    path = PACKAGE.parent / rel.with_suffix(".py")
    if not path.exists():
        path = PACKAGE.parent / rel / "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("stitch_jax")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("stitch_jax"):
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in MODULES else node.module)
    return found - {module}


MODULES = module_names()


def layer(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1:
        return -1  # the package itself
    if parts[1] in LAYER_OF:
        return LAYER_OF[parts[1]]
    raise AssertionError(f"{module} is in no layer of LAYERS; add it where ARCHITECTURE.md puts it")


@pytest.mark.parametrize("module", [m for m in MODULES if not m.endswith("__main__")])  # __main__ runs the CLI
def test_module_imports(module):
    importlib.import_module(module)


def test_no_module_imports_a_higher_layer():
    bad = [f"{m} (layer {layer(m)}) imports {i} (layer {layer(i)})"
           for m in MODULES for i in sorted(imports_of(m)) if layer(i) > layer(m) >= 0]
    assert not bad, "\n".join(bad)


def find_cycle(graph: dict) -> list | None:
    """One cycle of `graph` (node -> set of nodes) as a list of nodes ending where it starts, or None."""
    state = {}

    def visit(node, path):
        if state.get(node) == "done":
            return None
        if state.get(node) == "open":
            return path[path.index(node):] + [node]
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            cycle = visit(nxt, path + [node])
            if cycle:
                return cycle
        state[node] = "done"
        return None

    for node in sorted(graph):
        cycle = visit(node, [])
        if cycle:
            return cycle
    return None


def test_import_graph_has_no_cycle():
    cycle = find_cycle({m: imports_of(m) & set(MODULES) for m in MODULES})
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checkers_see_cycles_imports_and_unknown_layers():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    assert {"stitch_jax.envs.spec", "stitch_jax.envs.mjx_tasks"} <= imports_of("stitch_jax.envs.registry")
    assert layer("stitch_jax.estimators.base") > layer("stitch_jax.envs.rollout")
    assert layer("stitch_jax.policies.gaussian") < layer("stitch_jax.envs.probe") < layer("stitch_jax.training.ppo")
    assert layer("stitch_jax.diffusion.unet") < layer("stitch_jax.policies.diffusion_policy")
    assert layer("stitch_jax.training.ppo") < layer("stitch_jax.suites.build")
    with pytest.raises(AssertionError, match="no layer"):
        layer("stitch_jax.nowhere")
