"""Dependencies point one way: resp_env imports none of the others; scenarios and agents import only resp_env."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("resp_env", "scenarios", "agents", "training")
ALLOWED = {
    "resp_env": {"resp_env"},
    "scenarios": {"resp_env", "scenarios"},
    "agents": {"resp_env", "agents"},
    "training": set(PACKAGES),
}
# The versioned PettingZoo modules (PettingZoo naming puts them at resp_env.envs.*) wire a registered scenario into
# the wrapper: the one subpackage of resp_env that may import scenarios. Nothing else in resp_env imports it.
SUBPACKAGE_ALLOWED = {"resp_env/envs": {"resp_env", "scenarios"}}
# The model architectures must load without the training stack.
FORBIDDEN_THIRD_PARTY = {"agents": {"optax"}, "resp_env": {"optax"}}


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
        for folder, extra in SUBPACKAGE_ALLOWED.items():
            if path.relative_to(ROOT).as_posix().startswith(folder + "/"):
                allowed = extra
        bad = (imported & set(PACKAGES)) - allowed
        bad |= imported & FORBIDDEN_THIRD_PARTY.get(package, set())
        if bad:
            offenders.append(f"{path.relative_to(ROOT)} imports {sorted(bad)}")
    assert not offenders, "\n".join(offenders)


def test_the_checker_sees_a_violation(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import optax\nfrom training.train import train\n")
    assert {"optax", "training"} <= imported_top_levels(module)


def test_only_the_versioned_modules_reach_scenarios():
    """The core never imports ``resp_env.envs`` (that would pull ``scenarios`` into it)."""
    offenders = []
    for path in sorted((ROOT / "resp_env").rglob("*.py")):
        if path.relative_to(ROOT).as_posix().startswith("resp_env/envs/"):
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            if any(n == "resp_env.envs" or n.startswith("resp_env.envs.") for n in names):
                offenders.append(str(path.relative_to(ROOT)))
    assert not offenders, offenders
