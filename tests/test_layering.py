"""Dependencies point one way: resp_env imports none of the others; scenarios and agents import only resp_env;
wrappers (the host adapters) import resp_env, scenarios and agents, never training."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("resp_env", "scenarios", "agents", "wrappers", "training")
ALLOWED = {
    "resp_env": {"resp_env"},
    "scenarios": {"resp_env", "scenarios"},
    "agents": {"resp_env", "agents"},
    "wrappers": {"resp_env", "scenarios", "agents", "wrappers"},
    "training": set(PACKAGES),
}
# The model architectures and the host adapters must load without the training stack; the core hosts no adapter.
FORBIDDEN_THIRD_PARTY = {"agents": {"optax"}, "resp_env": {"optax", "pettingzoo"}, "wrappers": {"optax"}}


def imported_top_levels(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_point_one_way(package):
    offenders = []
    for path in sorted((ROOT / package).rglob("*.py")):
        imported = imported_top_levels(path)
        allowed = ALLOWED[package]
        bad = (imported & set(PACKAGES)) - allowed
        bad |= imported & FORBIDDEN_THIRD_PARTY.get(package, set())
        if bad:
            offenders.append(f"{path.relative_to(ROOT)} imports {sorted(bad)}")
    assert not offenders, "\n".join(offenders)


def test_the_checker_sees_a_violation(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import optax\nfrom training.train import train\n")
    assert {"optax", "training"} <= imported_top_levels(module)


def test_the_core_holds_no_host_adapter():
    """The PettingZoo/Gymnasium shells and the versioned modules live in ``wrappers``, not in ``resp_env``."""
    for moved in ("pettingzoo_env.py", "env_host.py", "envs"):
        assert not (ROOT / "resp_env" / moved).exists(), moved


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking_block(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
        or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def imported_modules(path: Path, known: set[str], root: Path = ROOT) -> set[str]:
    """The modules of ``known`` that ``path`` imports, wherever the import stands (a function-level import is a
    dependency too); ``if TYPE_CHECKING:`` blocks, which never run, are left out."""
    tree = ast.parse(path.read_text(), filename=str(path))
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    names: set[str] = set()

    def visit(node: ast.AST) -> None:
        if _is_type_checking_block(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import module`
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {imported for imported in names if imported in known} - {name}


def import_cycles(paths: list[Path], root: Path = ROOT) -> list[list[str]]:
    """Every group of modules that import each other, directly or through others (strongly connected
    components of more than one module, or a module importing itself), each sorted."""
    modules = {_module_name(p, root): p for p in paths}
    graph = {name: imported_modules(path, set(modules), root) for name, path in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def connect(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph[node]:
            if other not in index:
                connect(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                cycles.append(sorted(group))

    for name in sorted(graph):
        if name not in index:
            connect(name)
    return cycles


def test_no_import_cycle_between_modules():
    paths = [p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))]
    cycles = import_cycles(paths)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(group) for group in cycles)


def test_the_cycle_checker_sees_a_cycle(tmp_path):
    package = tmp_path / "training" / "data"
    package.mkdir(parents=True)
    (tmp_path / "training" / "__init__.py").write_text("")
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("def f():\n    from training.data.b import g\n")  # a function-level import
    (package / "b.py").write_text("from training.data import c\n")
    (package / "c.py").write_text("from . import a\n")  # relative
    (package / "d.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from training.data import a\n")
    paths = sorted(tmp_path.rglob("*.py"))
    assert import_cycles(paths, tmp_path) == [["training.data.a", "training.data.b", "training.data.c"]]
