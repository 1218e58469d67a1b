"""The package's layers: each package imports only from the packages below it (no cycle), no private
name crosses a package, and gen3jax modules are imported under their own names (no short aliases).

A pure syntax walk over every module (``ast``; nothing is imported), so it checks imports inside
functions too.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent / "gen3jax"

LAYERS = (
    ("gen3jax", "gen3jax.types", "gen3jax.units", "gen3jax.files"),
    ("gen3jax.model",),
    ("gen3jax.kinematics",),
    ("gen3jax.dynamics",),
    ("gen3jax.native",),
    ("gen3jax.control",),
    ("gen3jax.sim",),
    ("gen3jax.robot",),
    ("gen3jax.runtime",),
    ("gen3jax.sessions",),
    ("gen3jax.tuning",),
    ("gen3jax.verify",),
    ("gen3jax.bench",),
    ("gen3jax.cli",),
)
"""Bottom to top; a package may import from its own layer's package and the ones before it."""
RANK = {package: rank for rank, packages in enumerate(LAYERS) for package in packages}


def package_of(module: str) -> str:
    """``gen3jax.X`` of a module name (``gen3jax`` for the top-level package itself)."""
    parts = module.split(".")
    return ".".join(parts[:2])


def module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: pathlib.Path):
    """(line, imported module, imported names with their aliases) of every gen3jax import in a file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "gen3jax":
                    yield node.lineno, alias.name, [(alias.name.split(".")[-1], alias.asname)]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "gen3jax":
            yield node.lineno, node.module, [(alias.name, alias.asname) for alias in node.names]


MODULES = sorted(ROOT.rglob("*.py"))


def test_every_package_has_a_layer():
    packages = {package_of(module_name(p)) for p in MODULES}
    assert packages - set(RANK) == set(), "a new package needs its place in LAYERS"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT.parent)))
def test_imports_follow_the_layers(path):
    here = module_name(path)
    mine = package_of(here)
    problems = []
    for line, module, names in imports(path):
        theirs = package_of(module)
        if module == "gen3jax":  # ``from gen3jax import X``: X is a module or a name of the top package
            theirs_list = [package_of(f"gen3jax.{name}") if f"gen3jax.{name}" in RANK else "gen3jax"
                           for name, _ in names]
        else:
            theirs_list = [theirs]
        for target in theirs_list:
            if RANK[target] > RANK[mine]:
                problems.append(f"line {line}: {mine} (layer {RANK[mine]}) imports {module} (layer {RANK[target]})")
        for name, alias in names:
            if name.startswith("_") and not name.startswith("__") and theirs != mine:
                problems.append(f"line {line}: private name {name} imported from another package ({module})")
            if alias is not None and len(alias) <= 3:
                problems.append(f"line {line}: {module}.{name} imported as the short alias {alias!r}")
    assert problems == [], "\n".join(problems)


def test_the_check_finds_an_upward_import(tmp_path):
    """The walk itself: an upward import in a module is found (guards against a walk that sees nothing)."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from gen3jax.cli import main as m\n")
    found = list(imports(bad))
    assert found == [(2, "gen3jax.cli", [("main", "m")])]
    assert RANK[package_of(found[0][1])] > RANK["gen3jax.control"]
