"""The package's layers: each package imports only from the packages below it (no cycle), no module
imports itself back through others (no cycle between modules either), no private name crosses a
package, and gen3jax modules are imported under their own names (no short aliases).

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
    ("gen3jax.calibration",),
    ("gen3jax.sim",),
    ("gen3jax.robot",),
    ("gen3jax.runtime",),
    ("gen3jax.sessions",),
    ("gen3jax.tuning",),
    ("gen3jax.verify",),
    ("gen3jax.bench",),
    ("gen3jax.view",),
    ("gen3jax.cli",),
)
"""Bottom to top; a package may import from its own layer's package and the ones before it."""
RANK = {package: rank for rank, packages in enumerate(LAYERS) for package in packages}


def package_of(module: str) -> str:
    """``gen3jax.X`` of a module name (``gen3jax`` for the top-level package itself)."""
    parts = module.split(".")
    return ".".join(parts[:2])


def module_name(path: pathlib.Path, root: pathlib.Path = ROOT) -> str:
    """Dotted module name of a file under ``root`` (``gen3jax/control/step.py`` -> ``gen3jax.control.step``)."""
    rel = path.relative_to(root.parent).with_suffix("")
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


def module_edges(path: pathlib.Path, root: pathlib.Path) -> set[str]:
    """The gen3jax modules a file imports, those inside functions too: ``import a.b`` imports ``a.b``,
    ``from a import b`` imports the module ``a.b`` where ``b`` is one (a file or a package under
    ``root``), else ``a``; relative imports are resolved against the file's package."""
    here = module_name(path, root)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    top = root.name

    def is_module(name: str) -> bool:
        rel = pathlib.Path(*name.split(".")[1:])
        return (root / rel).with_suffix(".py").is_file() or (root / rel / "__init__.py").is_file()

    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.split(".")[0] == top)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] != top:
                continue
            for alias in node.names:
                candidate = f"{source}.{alias.name}"
                found.add(candidate if is_module(candidate) else source)
    found.discard(here)
    return found


def import_graph(root: pathlib.Path) -> dict[str, set[str]]:
    """Module name -> the modules of the package it imports (only those that exist under ``root``)."""
    paths = sorted(root.rglob("*.py"))
    names = {module_name(p, root) for p in paths}
    return {module_name(p, root): module_edges(p, root) & names for p in paths}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every elementary cycle of the graph, each once: it starts at its smallest module name and ends
    there again (``[a, b, a]``). A depth-first search from each module through larger names only."""
    found = []
    for start in sorted(graph):
        stack = [(start, [start])]
        while stack:
            node, path = stack.pop()
            for successor in sorted(graph[node], reverse=True):
                if successor == start:
                    found.append(path + [start])
                elif successor > start and successor not in path:
                    stack.append((successor, path + [successor]))
    return sorted(found)


def test_no_import_cycle_between_modules():
    """No module imports, directly or through others, a module that imports it back (imports inside
    functions count: they run, and an order that works today depends on who is imported first)."""
    found = cycles(import_graph(ROOT))
    assert found == [], f"{len(found)} import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def test_the_cycle_check_finds_a_cycle_through_a_function(tmp_path):
    """A synthetic package: a.py imports b at the top, b.py imports a's module inside a function
    (``from pkg import a``), c.py imports b by a relative import and nothing imports c back. The
    check must find exactly the one cycle pkg.a -> pkg.b -> pkg.a."""
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("import pkg.b\n")
    (package / "b.py").write_text("def f():\n    from pkg import a\n    return a\n")
    (package / "c.py").write_text("from . import b\nfrom .b import f\n")
    graph = import_graph(package)
    assert graph == {"pkg": set(), "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a"}, "pkg.c": {"pkg.b"}}
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.a"]]
