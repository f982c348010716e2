"""Data-parallel training over 2 host devices equals single-device training (float tolerance)."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import tempfile, jax, numpy as np
    from agents.transformer_cvae import TransformerCVAEConfig
    from training.train_transformer import synthetic_scene_samples, train_transformer
    assert len(jax.devices()) == 2, jax.devices()
    data = synthetic_scene_samples(0, 16, n_agents=3, history=4, horizon=4)
    config = TransformerCVAEConfig(n_layers=1, n_heads=2, embed=8, hidden=16, latent=4, history_steps=4,
                                   direct_u=True, batch_size=8, epochs=2, desired="constant_acceleration")
    out = tempfile.mkdtemp()
    one = train_transformer(config, data, out + "/one", devices=jax.devices()[:1], progress=False)
    two = train_transformer(config, data, out + "/two", devices=jax.devices(), progress=False)
    leaf = jax.tree_util.tree_leaves(two.model)[0]
    assert len(leaf.sharding.device_set) == 2, leaf.sharding
    worst = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                for a, b in zip(jax.tree_util.tree_leaves(one.model), jax.tree_util.tree_leaves(two.model)))
    assert one.steps == two.steps == 4
    print("WORST", worst)
    assert worst < 1e-4, worst
    """
)


def test_two_device_training_equals_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "WORST" in proc.stdout
