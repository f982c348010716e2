"""Data parallelism over 2 host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=2``, a subprocess).

Default: one ELBO value and gradient on a batch sharded over 2 devices equals the single-device one, and the
batch really is split. Slow: two whole training runs (one device vs two) end with equal parameters.
"""

import os
import subprocess
import sys
import textwrap

import pytest

PREAMBLE = textwrap.dedent(
    """
    import tempfile, jax, numpy as np, equinox as eqx
    from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
    from training.transformer.train import TransformerTrainConfig, synthetic_scene_samples, train_transformer, kl_schedule
    from training.losses import make_elbo_loss
    from training.sharding import data_mesh, replicate, shard_batch
    assert len(jax.devices()) == 2, jax.devices()
    data = synthetic_scene_samples(0, 16, n_agents=3, history=4, horizon=4)
    config = TransformerCVAEConfig(n_layers=1, n_heads=2, embed=8, hidden=16, latent=4, history_steps=4,
                                   direct_u=True, desired="constant_acceleration")
    training = TransformerTrainConfig(batch_size=8, epochs=2)
    def worst(a, b):
        return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
                   for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    """
)

GRADIENT = PREAMBLE + textwrap.dedent(
    """
    loss_fn = make_elbo_loss(kl_schedule(training))
    grad = eqx.filter_jit(eqx.filter_value_and_grad(loss_fn, has_aux=True))
    batch = jax.tree_util.tree_map(lambda x: x[:8], data)
    model = TransformerCVAE(config, jax.random.PRNGKey(0))
    key, step = jax.random.PRNGKey(3), np.int32(500)
    results = {}
    for n in (1, 2):
        mesh = data_mesh(jax.devices()[:n])
        sharded = shard_batch(batch, mesh)
        assert len(jax.tree_util.tree_leaves(sharded)[0].sharding.device_set) == n
        (loss, _), g = grad(replicate(model, mesh), sharded, key, step)
        results[n] = (loss, g)
    assert np.isfinite(float(results[1][0]))
    print("WORST", abs(float(results[1][0]) - float(results[2][0])), worst(results[1][1], results[2][1]))
    assert abs(float(results[1][0]) - float(results[2][0])) < 1e-5
    assert worst(results[1][1], results[2][1]) < 1e-5
    try:
        shard_batch(jax.tree_util.tree_map(lambda x: x[:3], data), data_mesh())
        raise AssertionError("an odd batch split over 2 devices")
    except ValueError as err:
        assert "does not split" in str(err)
    """
)

TRAINING = PREAMBLE + textwrap.dedent(
    """
    out = tempfile.mkdtemp()
    one = train_transformer(config, training, data, out + "/one", devices=jax.devices()[:1], progress=False)
    two = train_transformer(config, training, data, out + "/two", devices=jax.devices(), progress=False)
    leaf = jax.tree_util.tree_leaves(two.model)[0]
    assert len(leaf.sharding.device_set) == 2, leaf.sharding
    assert one.steps == two.steps == 4
    print("WORST", worst(one.model, two.model))
    assert worst(one.model, two.model) < 1e-4
    """
)


def _run_on_two_devices(script: str) -> str:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "WORST" in proc.stdout
    return proc.stdout


@pytest.mark.slow  # issue 33: the default suite's budget
def test_two_device_gradient_equals_one_device():
    _run_on_two_devices(GRADIENT)


@pytest.mark.slow
def test_two_device_training_equals_one_device():
    _run_on_two_devices(TRAINING)
