"""The corridor generator: reproduces its stated law, solves Problem 2, saves/loads with clear errors."""

import dataclasses
import json
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from resp_env.cbf import CBFParams
from resp_env.filter import FilterParams
from resp_env.gamma_laws import CorridorBimodalLaw, corridor_relative_x
from training.data.corridor import (
    FORMAT_VERSION,
    CorridorDataConfig,
    generate_corridor,
    load_corridor,
    save_corridor,
    to_scene_samples,
)

N_SCENES = 2000


@pytest.fixture(scope="module")
def dataset():
    return generate_corridor(N_SCENES, seed=3, progress=False)


def test_modes_are_balanced_and_gamma_follows_the_law(dataset):
    law = CorridorBimodalLaw()
    mode, gamma = dataset["mode"], dataset["gamma"]
    # Mode 0 w.p. 1/2: a 4-sigma binomial band.
    assert abs(mode.mean() - 0.5) < 4 * np.sqrt(0.25 / N_SCENES)
    dx = np.asarray(corridor_relative_x(jnp.asarray(dataset["states"])))
    means = np.asarray(law.mode_means(jnp.asarray(dx)))
    residual = (gamma[:, 0] - means[np.arange(N_SCENES), mode]) / law.sigma
    # Within its mode gamma_1 is N(mean(dx), sigma^2): KS test against the standard normal at a fixed seed.
    assert stats.kstest(residual, "norm").pvalue > 1e-3
    assert abs(residual.mean()) < 4 / np.sqrt(N_SCENES)
    np.testing.assert_allclose(gamma[:, 1], 1.0 - gamma[:, 0], atol=1e-6)
    # More skew as the agents' x-distance grows: |gamma_1 - 0.5| correlates with dx.
    assert stats.spearmanr(dx, np.abs(gamma[:, 0] - 0.5)).statistic > 0.3


def test_controls_solve_problem_2(dataset):
    beta1 = dataset.config.filter.beta1
    free = ~dataset["active"]
    assert 0.2 < free.mean() < 0.8  # both regimes are present
    gamma, u_des, u = dataset["gamma"][free], dataset["u_des"][free], dataset["u"][free]
    # Unconstrained closed form: u_i = gamma_i / (gamma_i + beta1) u_des_i.
    expected = gamma[..., None] / (gamma[..., None] + beta1) * u_des
    np.testing.assert_allclose(u, expected, atol=2e-4)
    # Constrained scenes deviate from that closed form (the pair row binds).
    act = dataset["active"]
    shrunk = dataset["gamma"][act][..., None] / (dataset["gamma"][act][..., None] + beta1) * dataset["u_des"][act]
    assert np.median(np.abs(dataset["u"][act] - shrunk).max(axis=(1, 2))) > 1e-2
    assert dataset["converged"].mean() > 0.99


def test_deterministic_in_seed_and_prefix_stable(dataset):
    small = generate_corridor(40, seed=3, progress=False)
    for name in ("states", "gamma", "u"):
        np.testing.assert_allclose(small[name], dataset[name][:40], atol=1e-6)
    other = generate_corridor(40, seed=4, progress=False)
    assert not np.allclose(other["states"], small["states"])


def test_save_load_round_trip(dataset, tmp_path):
    path = save_corridor(tmp_path / "sub" / "c.npz", dataset)
    loaded = load_corridor(path)
    assert loaded.seed == 3 and loaded.config == dataset.config and len(loaded) == N_SCENES
    for name, value in dataset.arrays.items():
        np.testing.assert_array_equal(loaded[name], value)
    assert [p.name for p in path.parent.iterdir()] == ["c.npz"]  # no temporary left behind


def _rewrite_header(path, edit) -> None:
    with np.load(path) as data:
        contents = {k: data[k] for k in data.files}
    header = edit(json.loads(contents["header"].tobytes().decode()))
    contents["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(path, **contents)


def test_the_file_records_the_whole_filter_spec_and_version_1_files_still_load(dataset, tmp_path):
    spec = FilterParams(beta2=500.0, cbf=CBFParams(kind="collision_cone", alpha=2.0, margin=0.1))
    config = CorridorDataConfig(filter=spec, chunk=64)
    path = save_corridor(tmp_path / "spec.npz", dataclasses.replace(dataset.subset(np.arange(5)), config=config))
    with np.load(path) as data:
        header = json.loads(data["header"].tobytes().decode())
    assert header["format_version"] == FORMAT_VERSION == 2
    assert header["config"]["filter"] == spec.to_dict() and header["config"]["filter"]["cbf"]["kind"] == "collision_cone"
    assert load_corridor(path).config == config
    # A version-1 file (four flat filter fields; the rest was FilterParams' defaults) loads with that spec.
    flat = {"corridor": {}, "law": {}, "beta1": 0.1, "beta2": 250.0, "u_max": 4.0, "solver": "structured",
            "chunk": 64}
    _rewrite_header(path, lambda h: h | {"format_version": 1, "config": flat})
    old = load_corridor(path)
    assert old.config == CorridorDataConfig(filter=FilterParams(beta2=250.0, u_max=4.0), chunk=64)
    assert old.config.filter.cbf == CBFParams() and old.config.filter.objective == "paper"


def test_scene_samples_are_ego_centred_with_one_step_history(dataset):
    samples = to_scene_samples(dataset.subset(np.arange(10)))
    assert samples.history.shape == (10, 1, 2, 6) and samples.states.shape == (10, 2, 4)
    assert samples.future.shape == (10, 1, 2, 2)
    np.testing.assert_allclose(samples.states[:, 0, :2], 0.0, atol=1e-6)
    np.testing.assert_allclose(samples.states[:, 0, 3], 0.0, atol=1e-6)  # x-axis along the ego's velocity
    dx_world = np.abs(dataset["states"][:10, 0, 0] - dataset["states"][:10, 1, 0])
    np.testing.assert_allclose(np.asarray(corridor_relative_x(jnp.asarray(samples.states))), dx_world, atol=1e-5)
    assert samples.gamma_known.all()


def test_unreadable_and_wrong_version_files_give_clear_errors(dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such resp corridor dataset"):
        load_corridor(tmp_path / "missing.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip file")
    with pytest.raises(ValueError, match="not a readable resp corridor dataset"):
        load_corridor(garbage)
    no_header = tmp_path / "plain.npz"
    np.savez(no_header, states=np.zeros(3))
    with pytest.raises(ValueError, match="it lacks header"):
        load_corridor(no_header)
    path = save_corridor(tmp_path / "old.npz", dataset.subset(np.arange(5)))
    with np.load(path) as data:
        contents = {k: data[k] for k in data.files}
    header = json.loads(contents["header"].tobytes().decode())
    header["format_version"] = FORMAT_VERSION + 1
    contents["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(path, **contents)
    with pytest.raises(ValueError, match="format version"):
        load_corridor(path)
    assert zipfile.is_zipfile(path)


def test_bad_config_values_are_rejected():
    with pytest.raises(ValueError, match="unknown corridor option"):
        CorridorDataConfig(corridor={"lenght": 3.0})
    with pytest.raises(ValueError, match="exactly 2 agents"):
        CorridorDataConfig(corridor={"n_agents": 3})
    with pytest.raises(ValueError, match="beta1"):
        CorridorDataConfig(filter=FilterParams(beta1=0.0, objective="constraint_only"))
    with pytest.raises(ValueError, match="n must be"):
        generate_corridor(0, seed=0, progress=False)
