"""The package's layering, read from the source with ``ast`` (imports inside functions count).

Layers import downward only: base (``rdjax``, ``rdjax.errors``, ``rdjax.io``, ``rdjax.config``
and its two section modules, ``rdjax.overrides``)
< numerics < data < models < eval < env < learn < cli < bench.  ``rdjax.numerics`` (float64,
numpy / jax) imports no flax, optax, orbax or matplotlib, and the import graph of the package
has no cycle.  A module outside this list is an error: every module belongs to a layer."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "rdjax"
LAYERS = ("base", "numerics", "data", "models", "eval", "env", "learn", "cli", "bench")
BASE = {"rdjax", "rdjax.errors", "rdjax.io", "rdjax.config", "rdjax.config.sections",
        "rdjax.config.stages", "rdjax.overrides"}
FORBIDDEN_IN_NUMERICS = ("flax", "optax", "orbax", "matplotlib")


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def layer_of(mod: str) -> str:
    if mod in BASE:
        return "base"
    if mod == "rdjax.__main__":  # python -m rdjax: the command line
        return "cli"
    parts = mod.split(".")
    if len(parts) >= 2 and parts[1] in LAYERS:
        return parts[1]
    raise AssertionError(f"{mod} belongs to no layer; put it in one of {LAYERS}")


def imports_of(path: Path) -> list[tuple[str, int]]:
    """(imported module, line) for every import in the file, at any depth; ``from rdjax.x
    import y`` counts as rdjax.x.y where that is a module of the package."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                out.append((full if full in MODULES else node.module, node.lineno))
    return out


FILES = sorted(PKG.rglob("*.py"))
MODULES = {module_name(p): p for p in FILES}


def rdjax_imports(path: Path) -> list[tuple[str, int]]:
    return [(m, ln) for m, ln in imports_of(path) if m == "rdjax" or m.startswith("rdjax.")]


def test_every_module_has_a_layer():
    for mod in MODULES:
        layer_of(mod)


@pytest.mark.parametrize("mod", sorted(m for m in MODULES if m.startswith("rdjax.numerics")))
def test_numerics_imports_no_ml_or_plotting(mod):
    bad = [(m, ln) for m, ln in imports_of(MODULES[mod])
           if m.split(".")[0] in FORBIDDEN_IN_NUMERICS]
    assert not bad, f"{mod} imports {bad}"


def test_no_module_imports_from_a_layer_above_it():
    bad = []
    for mod, path in MODULES.items():
        here = LAYERS.index(layer_of(mod))
        for target, ln in rdjax_imports(path):
            if target == "rdjax":
                continue
            while target not in MODULES and "." in target:  # a name in a module
                target = target.rsplit(".", 1)[0]
            there = LAYERS.index(layer_of(target))
            if there > here:
                bad.append(f"{mod}:{ln} ({LAYERS[here]}) imports {target} ({LAYERS[there]})")
    assert not bad, "\n".join(bad)


def test_import_graph_has_no_cycle():
    graph = {}
    for mod, path in MODULES.items():
        deps = set()
        for target, _ in rdjax_imports(path):
            while target not in MODULES and "." in target:
                target = target.rsplit(".", 1)[0]
            if target in MODULES and target != mod and target != "rdjax":
                deps.add(target)
        graph[mod] = deps
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in graph[m]:
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)


def test_the_checker_sees_a_violation(tmp_path):
    """The rules are not vacuous: an upward import inside a function is found."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from rdjax.learn.supervised import train_model\n")
    assert ("rdjax.learn.supervised", 2) in rdjax_imports(f)
    assert LAYERS.index(layer_of("rdjax.learn.supervised")) > LAYERS.index("numerics")
