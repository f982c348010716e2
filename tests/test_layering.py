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
