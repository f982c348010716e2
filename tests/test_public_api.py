"""The public API: every exported name resolves, internals stay in their modules, imports have no side effects."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import agents
import resp_env
import wrappers

REPO = Path(__file__).resolve().parents[1]


def test_every_public_name_resolves_and_internals_are_not_exported():
    for package in (resp_env, agents, wrappers):
        for name in package.__all__:
            assert getattr(package, name) is not None, name
    for needed in ("Scene", "SceneSample", "VectorEnv", "responsibility_filter", "rollout", "reset"):
        assert needed in resp_env.__all__
    assert {"RespParallelEnv", "RespGymEnv", "RespVectorEnv", "EgoVectorEnv"} <= set(wrappers.__all__)
    for internal in ("build_qp", "dense_inequalities", "pair_rows", "pad_scene"):
        with pytest.raises(AttributeError, match="internals"):
            getattr(resp_env, internal)
    assert {"ResponsibilityModel", "MLPCVAE", "TransformerCVAE", "load_model", "load_policy"} <= set(agents.__all__)


def test_imports_are_cheap_and_leave_matplotlib_alone():
    # Importing the packages (and the whole training stack) loads no JAX by itself and never picks a backend.
    script = textwrap.dedent(
        """
        import sys
        import resp_env, agents, training.cli, wrappers
        assert "jax" not in sys.modules, "import resp_env/agents/training.cli/wrappers loaded jax"
        import training.train, training.run_folder, training.simulate, training.counterfactual.replay
        assert "matplotlib.pyplot" not in sys.modules, "pyplot imported at import time"
        import matplotlib
        assert matplotlib.rcParams._get_backend_or_none() is None, "a backend was chosen at import time"
        print("ok")
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=120,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "MPLBACKEND": ""})
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
