"""The package's import graph: each subpackage imports only those below it (lazy imports inside functions
included), and no two modules import each other at load time, directly or around a loop."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cronus_jax"
# Lowest first: the networks, then what runs them, then what evaluates and combines them.
LAYERS = ("model", "text", "cli", "weights", "robustness", "sim", "data", "train", "inference", "evaluation",
          "tools", "experiments")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(node: ast.AST) -> list[str]:
    """The cronus_jax modules an import statement names (a `from a import b` names a.b where that is a module)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "cronus_jax"]
    if not isinstance(node, ast.ImportFrom) or node.level or not (node.module or "").startswith("cronus_jax"):
        return []
    return [node.module] + [f"{node.module}.{a.name}" for a in node.names]


def import_edges(load_time_only: bool) -> dict[str, set[str]]:
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    edges = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        nodes = tree.body if load_time_only else ast.walk(tree)
        found = set()
        for node in nodes:
            found.update(m for m in imported(node) if m in modules and m != name)
        edges[name] = found
    return edges


def subpackage(module: str) -> str:
    return module.split(".")[1] if module.count(".") else ""


def test_every_subpackage_is_in_a_layer():
    present = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    present |= {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    assert present == set(LAYERS), f"add {sorted(present - set(LAYERS))} to LAYERS, or drop {sorted(set(LAYERS) - present)}"


def upward_imports(edges: dict[str, set[str]], layer: str) -> list[tuple[str, str]]:
    """(module of `layer`, the module of a higher layer it imports)."""
    rank = {name: i for i, name in enumerate(LAYERS)}
    return sorted((module, target) for module, targets in edges.items() if subpackage(module) == layer
                  for target in targets if subpackage(target) and rank[subpackage(target)] > rank[layer])


@pytest.mark.parametrize("layer", LAYERS)
def test_a_layer_imports_only_the_layers_below_it(layer):
    upward = upward_imports(import_edges(load_time_only=False), layer)
    assert not upward, f"{layer} imports a higher layer: {upward}"


def test_no_import_loop_at_load_time():
    edges = import_edges(load_time_only=True)
    done, stack = set(), []

    def visit(module: str) -> None:
        if module in stack:
            loop = stack[stack.index(module):] + [module]
            pytest.fail("import loop: " + " -> ".join(loop))
        if module in done:
            return
        stack.append(module)
        for target in sorted(edges[module]):
            visit(target)
        stack.pop()
        done.add(module)

    for module in sorted(edges):
        visit(module)


def test_the_checker_sees_a_lazy_upward_import():
    """An import of evaluation inside a function of model is an upward edge; one of model from evaluation is not."""
    tree = ast.parse("def f():\n    from cronus_jax.evaluation import sweep\n")
    targets = {m for node in ast.walk(tree) for m in imported(node)}
    assert targets == {"cronus_jax.evaluation", "cronus_jax.evaluation.sweep"}
    edges = {"cronus_jax.model.cronus": targets, "cronus_jax.evaluation.sweep": {"cronus_jax.model.cronus"}}
    assert upward_imports(edges, "model") == [("cronus_jax.model.cronus", "cronus_jax.evaluation"),
                                              ("cronus_jax.model.cronus", "cronus_jax.evaluation.sweep")]
    assert upward_imports(edges, "evaluation") == []
