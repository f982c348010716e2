"""One filter spec end to end: ``FilterParams`` / ``CBFParams`` round-trip losslessly, model configs embed them
whole, old flattened checkpoints migrate, ``--cbf-gain`` sets the active kind's gain, every closed-loop consumer
uses the checkpoint's filter, and ``resp train transformer`` + ``resp eval transformer --table --yield`` run end
to end on a fixture cache the test writes."""

import argparse
import dataclasses
import json
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from agents.checkpoint import checkpoint_paths, load_model, save_model
from agents.config import filter_from_dict
from agents.mlp_cvae import MLPCVAE, MLPCVAEConfig
from agents.policies import FixedGammaPolicy, GammaOverride, ResponsibilityCVAEPolicy
from agents.transformer_cvae import TRANSFORMER_FILTER, TransformerCVAEConfig
from resp_env.cbf import CBF_KINDS, CBFParams
from resp_env.cbf_kinds import with_gain
from resp_env.filter import FilterParams


def _changed(value):
    """A value of the same type that differs from ``value``."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, str):
        return value
    if value is None:
        return 7
    return value * 1.5 + 0.25


def _every_field_changed() -> FilterParams:
    cbf = CBFParams(**{f.name: _changed(getattr(CBFParams(), f.name)) for f in dataclasses.fields(CBFParams)
                       if f.name != "kind"}, kind="braking")
    values = {f.name: _changed(getattr(FilterParams(), f.name)) for f in dataclasses.fields(FilterParams)
              if f.name not in ("cbf", "solver", "objective")}
    values["tol"] = 1e-5
    values.update(beta1=5e-5, objective="constraint_only")  # the other objective, with a beta1 that makes it
    return FilterParams(**values, cbf=cbf, solver="qpax")


def test_filter_params_round_trip_every_field_through_json_and_model_configs():
    params = _every_field_changed()
    default = FilterParams()
    for f in dataclasses.fields(FilterParams):  # the test covers every field: each one differs from its default
        assert getattr(params, f.name) != getattr(default, f.name), f.name
    for f in dataclasses.fields(CBFParams):
        assert getattr(params.cbf, f.name) != getattr(default.cbf, f.name), f.name
    back = FilterParams.from_dict(json.loads(json.dumps(params.to_dict())))
    assert back == params and hash(back) == hash(params)
    assert CBFParams.from_dict(params.cbf.to_dict()) == params.cbf
    for config_cls in (MLPCVAEConfig, TransformerCVAEConfig):
        config = config_cls(filter=dataclasses.replace(params, iterations=12))
        again = config_cls.from_dict(json.loads(json.dumps(config.to_dict())))
        assert again == config and again.filter == config.filter
    with pytest.raises(ValueError, match="unknown FilterParams field"):
        FilterParams.from_dict({"beta3": 1.0})
    with pytest.raises(ValueError, match="unknown CBFParams field"):
        FilterParams.from_dict({"cbf": {"gain": 1.0}})
    with pytest.raises(ValueError, match="beta1"):
        filter_from_dict({"beta1": -1.0})


# The transformer default filter as the old ``FilterConfig`` wrote it (flattened, 12 fields).
LEGACY_TRANSFORMER_FILTER = {
    "beta1": 0.1, "beta2": 1000.0, "gamma_margin": 0.01, "u_max": 5.0, "solver": "structured", "iterations": 12,
    "cbf_a1": 4.0, "cbf_a2": 4.0, "cbf_margin": 0.0, "cbf_kind": "distance", "cbf_alpha": 1.0, "cbf_horizon_s": 3.0,
}


def test_old_flattened_checkpoints_keep_loading(tmp_path):
    assert filter_from_dict(LEGACY_TRANSFORMER_FILTER) == TRANSFORMER_FILTER
    cone = dict(LEGACY_TRANSFORMER_FILTER, cbf_kind="collision_cone_horizon", cbf_alpha=2.0, cbf_horizon_s=2.5)
    assert filter_from_dict(cone).cbf == dataclasses.replace(TRANSFORMER_FILTER.cbf, kind="collision_cone_horizon",
                                                              alpha=2.0, horizon_s=2.5)
    config = MLPCVAEConfig(n_agents=2, hidden_width=8)
    model = MLPCVAE(config, jax.random.PRNGKey(0))
    stem = save_model(tmp_path / "m", model)
    _, json_path = checkpoint_paths(stem)
    header = json.loads(json_path.read_text())
    header["config"]["filter"] = dict(LEGACY_TRANSFORMER_FILTER, iterations=None, cbf_a1=1.0, cbf_a2=1.0,
                                      cbf_margin=0.05)
    json_path.write_text(json.dumps(header))
    loaded = load_model(stem)
    assert loaded.filter_params == FilterParams()  # the old layout meant the default filter


def _train_args(**flags):
    values = dict(direct_u=False, activation=None, epochs=None, max_steps=None, output_bias=None,
                  learning_rate=None, free_nats=None, cbf_kind=None, cbf_gain=None, cbf_margin=None, objective=None, seed=0,
                  paper=False, history_steps=None)
    values.update(flags)
    return argparse.Namespace(**values)


def test_cbf_gain_sets_the_gain_of_the_active_kind():
    from training.cli.transformer import transformer_configs

    quick, _ = transformer_configs(_train_args(cbf_gain=3.0), "linear_feedback", recommended=False)
    assert quick.filter.cbf.kind == "distance" and (quick.filter.cbf.a1, quick.filter.cbf.a2) == (3.0, 3.0)
    recommended, training = transformer_configs(_train_args(cbf_gain=3.0), "linear_feedback", recommended=True)
    assert recommended.filter.cbf.kind == "collision_cone_horizon" and recommended.filter.cbf.alpha == 3.0
    assert recommended.filter.cbf.a1 == TRANSFORMER_FILTER.cbf.a1 and training.max_steps == 300
    braking, _ = transformer_configs(_train_args(cbf_kind="braking", cbf_gain=0.5), "x", recommended=False)
    assert braking.filter.cbf.kind == "braking" and braking.filter.cbf.alpha == 0.5
    for kind in CBF_KINDS:
        cbf = with_gain(CBFParams(kind=kind), 2.5)
        assert (cbf.a1 == cbf.a2 == 2.5) if kind == "distance" else cbf.alpha == 2.5


def test_cbf_margin_sets_the_radius_margin_and_refuses_a_negative_one():
    from training.cli.transformer import transformer_configs

    default, _ = transformer_configs(_train_args(cbf_kind="conflict_point"), "linear_feedback", recommended=True)
    config, _ = transformer_configs(_train_args(cbf_kind="conflict_point", cbf_margin=0.2), "linear_feedback", recommended=True)
    assert config.filter.cbf.margin == 0.2 and config.filter.cbf.kind == "conflict_point"
    assert dataclasses.replace(config.filter.cbf, margin=default.filter.cbf.margin) == default.filter.cbf
    with pytest.raises(ValueError, match="--cbf-margin"):
        transformer_configs(_train_args(cbf_margin=-0.1), "linear_feedback", recommended=False)


def test_history_steps_flag_sets_the_context_length_and_refuses_zero():
    from training.cli.transformer import transformer_configs

    default, _ = transformer_configs(_train_args(), "linear_feedback", recommended=True)
    longer, _ = transformer_configs(_train_args(history_steps=30), "linear_feedback", recommended=True)
    assert longer.history_steps == 30 and dataclasses.replace(longer, history_steps=default.history_steps) == default
    with pytest.raises(ValueError, match="--history-steps"):
        transformer_configs(_train_args(history_steps=0), "linear_feedback", recommended=False)


def test_objective_flag_and_with_objective_switch_only_the_objective_numbers():
    from resp_env.filter import CONSTRAINT_ONLY_SETTING
    from training.cli.transformer import transformer_configs

    config, _ = transformer_configs(_train_args(cbf_kind="conflict_point", objective="constraint_only"), "x", recommended=True)
    f = config.filter
    assert f.objective == "constraint_only" and f.beta1 == f.gamma_margin == CONSTRAINT_ONLY_SETTING
    assert f.cbf.kind == "conflict_point" and f.solver == TRANSFORMER_FILTER.solver
    back = f.with_objective("paper")
    assert back.objective == "paper" and (back.beta1, back.gamma_margin) == (FilterParams().beta1, FilterParams().gamma_margin)
    assert back.with_objective("paper") is back and back.cbf == f.cbf
    along = f.with_objective("along_track")  # from constraint_only: the defaults' numbers, like "paper"
    assert along.objective == "along_track" and (along.beta1, along.gamma_margin) == (back.beta1, back.gamma_margin)
    tuned = dataclasses.replace(back, beta1=0.3).with_objective("along_track")  # paper <-> along_track keeps beta1
    assert tuned.beta1 == 0.3 and tuned.with_objective("paper").beta1 == 0.3
    config, _ = transformer_configs(_train_args(cbf_kind="conflict_point", objective="along_track"), "x", recommended=True)
    assert config.filter.objective == "along_track" and config.filter.beta1 == FilterParams().beta1
    # The conflict-point kind trains under along_track unless told otherwise; the other kinds under the paper's.
    for kind, objective in (("conflict_point", "along_track"), ("distance", "paper"), (None, "paper")):
        default, _ = transformer_configs(_train_args(cbf_kind=kind), "x", recommended=True)
        assert default.filter.objective == objective, kind
    told, _ = transformer_configs(_train_args(cbf_kind="conflict_point", objective="paper"), "x", recommended=True)
    assert told.filter.objective == "paper"
    assert FilterParams.from_dict(config.filter.to_dict()) == config.filter
    with pytest.raises(ValueError, match="unknown filter objective"):
        f.with_objective("selfish")
    with pytest.raises(ValueError, match="'paper' and 'along_track' beta1 above it"):
        FilterParams(objective="along_track", beta1=CONSTRAINT_ONLY_SETTING)


def test_closed_loop_consumers_use_the_checkpoint_filter():
    from training.counterfactual.replay import replay_params

    spec = FilterParams(beta1=0.2, tol=1e-5, cbf=CBFParams(kind="collision_cone_horizon", margin=0.15, alpha=2.0))
    model = MLPCVAE(MLPCVAEConfig(n_agents=2, hidden_width=8, filter=spec), jax.random.PRNGKey(0))
    policy = ResponsibilityCVAEPolicy(model, n_slots=2, joint=True)
    assert policy.filter_params == spec
    override = GammaOverride(policy, np.zeros(2, bool), np.zeros(2))
    assert override.filter_params == spec and FixedGammaPolicy().filter_params is None
    replay = SimpleNamespace(dt=0.1, n_slots=2, desired_gain=0.5)
    from resp_env.env_types import EnvParams

    def acting(policy):  # the replay widens only gamma_max (counterfactual modes reach beyond the trained range)
        used = replay_params(replay, policy, 5).filter
        return dataclasses.replace(used, gamma_max=FilterParams().gamma_max)

    assert acting(override) == spec
    assert acting(GammaOverride(FixedGammaPolicy(), np.zeros(2, bool), np.zeros(2))) == EnvParams().filter


def _crossing_cache(tmp_path):
    """A fixture cache: two crossing streams at 10 Hz (each agent's partner crosses 1.5 s later: it yields)."""
    from training.cli import main
    from training.data.export import export_rollout

    n, pairs = 200, 3
    t = np.arange(n) * 0.1
    states = np.zeros((n, 2 * pairs, 4))
    present = np.zeros((n, 2 * pairs), bool)
    for k in range(pairs):
        t0 = 4.0 + 4.0 * k
        east, north = 2 * k, 2 * k + 1
        states[:, east] = np.stack([5.0 * (t - t0), 0 * t, 5.0 + 0 * t, 0 * t], -1)
        states[:, north] = np.stack([0 * t, 4.0 * (t - t0 - 1.5), 0 * t, 4.0 + 0 * t], -1)
        present[:, [east, north]] = (np.abs(states[:, [east, north], :2]).max(-1) < 25.0)
    export_rollout(tmp_path / "data", "x", states, present, list(range(1, 2 * pairs + 1)), np.full(2 * pairs, 4.5),
                   np.full(2 * pairs, 1.8), np.zeros(2 * pairs, int))
    cache = tmp_path / "cache.npz"
    assert main(["data", "interaction", "--root", str(tmp_path / "data"), "--scenario", "x", "--out", str(cache),
                 "--desired", "constant_acceleration", "--history", "10", "--horizon", "30",
                 "--block-frames", "50"]) == 0
    return cache


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    from training.cli import main

    tmp_path = tmp_path_factory.mktemp("e2e")
    cache = _crossing_cache(tmp_path)
    run = tmp_path / "run"
    assert main(["train", "transformer", "--data", str(cache), "--quick", "--max-steps", "2", "--cbf-kind",
                 "collision_cone_horizon", "--cbf-gain", "2.0", "--out", str(run)]) == 0
    return cache, run


# Slow marker (issue 33): the CLI's transformer train + eval end to end compiles a training step and the rollouts
# (about 170 s); assertions unchanged.
@pytest.mark.slow
def test_train_and_eval_transformer_end_to_end(trained_run, capsys):
    from training.cli import main

    cache, run = trained_run
    model = load_model(run / "model")
    cbf = model.filter_params.cbf
    assert (cbf.kind, cbf.alpha) == ("collision_cone_horizon", 2.0)
    assert model.filter_params == dataclasses.replace(TRANSFORMER_FILTER, cbf=cbf)
    saved = json.loads((run / "model.json").read_text())["config"]["filter"]
    assert saved == model.filter_params.to_dict()
    out = run.parent / "eval"
    assert main(["eval", "transformer", "--run", str(run), "--data", str(cache), "--table", "--yield",
                 "--samples", "2", "--max-scenes", "8", "--no-baselines", "--out", str(out)]) == 0
    capsys.readouterr()
    assert (out / "results.csv").exists() and (out / "results.md").exists() and (out / "yield.json").exists()
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) >= 2 and "responsibility" in rows[1]
    json.loads((out / "yield.json").read_text())
    # --split all: the whole cache, for a model trained on another recording; --table and --yield both use it
    whole = run.parent / "eval_all"
    assert main(["eval", "transformer", "--run", str(run), "--data", str(cache), "--split", "all", "--table", "--yield",
                 "--samples", "2", "--max-scenes", "8", "--no-baselines", "--out", str(whole)]) == 0
    capsys.readouterr()
    assert json.loads((whole / "eval.json").read_text())["settings"]["split"] == "all"
    assert json.loads((whole / "yield.json").read_text())["split"] == "all"


# Slow marker (issue 33, session 12): about 30 s cold (the filter eagerly, single and batched, with and without
# offsets: ~450 programs); assertions unchanged.
@pytest.mark.slow
def test_offsets_take_each_pair_row_between_its_closest_discs():
    """``responsibility_filter(..., offsets=)``: the rows of multi-disc agents (``resp_env.geometry``), as
    ``training.data.constraint_stats`` needs them, with the filter's own convergence check and diagnostics."""
    import jax.numpy as jnp

    from resp_env.filter import batched_filter, responsibility_filter

    # Side by side 3 m apart in y, same velocity, pushing towards each other; each has a second disc 1 m towards
    # the other, so the closest discs are 1 m apart (centre distance 3 m).
    states = jnp.array([[0.0, 0.0, 2.0, 0.0], [0.0, 3.0, 2.0, 0.0]])
    radii, present, gamma = jnp.array([0.5, 0.5]), jnp.array([True, True]), jnp.array([1.0, 1.0])
    u_des = jnp.array([[0.0, 1.0], [0.0, -1.0]])
    offsets = jnp.array([[[0.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [0.0, -1.0]]])
    params = FilterParams()
    single = responsibility_filter(u_des, states, gamma, present, radii, params)
    discs = responsibility_filter(u_des, states, gamma, present, radii, params, offsets=offsets)
    centres = np.asarray(states[:, None, :2] + offsets)  # (N, K, 2)
    gap = np.linalg.norm(centres[0][:, None] - centres[1][None, :], axis=-1).min() - 1.0 - params.cbf.margin
    assert float(discs.diagnostics.min_distance) == pytest.approx(gap, abs=1e-5)  # -0.05: the discs overlap
    assert float(single.diagnostics.min_distance) == pytest.approx(3.0 - 1.0 - params.cbf.margin, abs=1e-5)
    assert bool(discs.diagnostics.converged) and bool(discs.diagnostics.active_pairs[0])
    assert float(discs.u[0, 1]) < float(single.u[0, 1]) - 0.5  # the closer discs hold the agents apart
    one_disc = responsibility_filter(u_des, states, gamma, present, radii, params, offsets=jnp.zeros((2, 1, 2)))
    np.testing.assert_allclose(np.asarray(one_disc.u), np.asarray(single.u), atol=1e-6)
    batch = batched_filter(*(jnp.stack([a, a]) for a in (u_des, states, gamma, present, radii)), params,
                           offsets=jnp.stack([offsets, jnp.zeros_like(offsets)]))
    np.testing.assert_allclose(np.asarray(batch.u[0]), np.asarray(discs.u), atol=1e-6)
    np.testing.assert_allclose(np.asarray(batch.u[1]), np.asarray(single.u), atol=1e-6)
