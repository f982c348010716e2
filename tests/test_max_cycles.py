"""``max_cycles`` is a runtime value: the host faces (Gymnasium, its vector env, PettingZoo) compile one program per
configuration for every horizon (``wrappers.host.compiled_params``; the horizon travels in ``EnvState.time_limit``),
episodes still end exactly at the horizon asked for, and the first call of a compiled reset / step says so on
stderr. Compilations are counted with JAX's own trace events (``jax.monitoring``: every new program is traced,
even one the persistent cache then loads). The configuration is tests/test_vector_autoreset.py's."""

import contextlib

import gymnasium
import jax
import numpy as np
import pytest
from jax._src.dispatch import JAXPR_TRACE_EVENT

import wrappers  # noqa: F401  (registers the ids)
from test_vector_autoreset import CONFIG, ENV_ID, actions
from wrappers.envs import corridor_v0
from wrappers.host import announce_compile


@contextlib.contextmanager
def traced_programs():
    """Collects the count of programs JAX traces (compiles) inside the block."""
    count = [0]

    def listen(event, duration, **kwargs):
        if event == JAXPR_TRACE_EVENT:
            count[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield count
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def gym_episode_length(max_cycles: int) -> int:
    env = gymnasium.make(ENV_ID, **CONFIG, max_cycles=max_cycles)
    env.reset(seed=0)
    for t in range(max_cycles + 5):
        _, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
        if terminated or truncated:
            assert truncated and not terminated  # the corridor's ego cannot arrive this fast
            return t + 1
    raise AssertionError("the episode did not end")


def pettingzoo_episode_length(max_cycles: int) -> int:
    env = corridor_v0.parallel_env(**CONFIG, max_cycles=max_cycles)
    env.reset(seed=1)
    steps = 0
    while env.agents:
        *_, truncated, _ = env.step({a: env.action_space(a).sample() for a in env.agents})
        steps += 1
    assert all(truncated.values())
    return steps


@pytest.mark.parametrize("episode_length", [gym_episode_length, pettingzoo_episode_length],
                         ids=["gymnasium", "pettingzoo"])
def test_a_new_max_cycles_compiles_nothing(episode_length, capfd):
    with traced_programs() as first:
        assert episode_length(4) == 4  # compiles this configuration's reset and step, unless an earlier test did
    announced = capfd.readouterr().err
    if first[0]:  # a first call announced its compile, one line each
        assert "resp: compiling corridor reset (first call only, cached afterwards)...\n" in announced
        assert "resp: compiling corridor step (first call only, cached afterwards)...\n" in announced
    with traced_programs() as traced:
        assert episode_length(9) == 9
        assert episode_length(6) == 6
    assert traced[0] == 0
    assert capfd.readouterr().err == ""  # nothing compiled, nothing announced


def test_the_vector_env_truncates_at_its_max_cycles_without_a_recompile():
    first = gymnasium.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", **CONFIG, max_cycles=5)
    first.reset(seed=0)
    first.step(actions()[0])
    with traced_programs() as traced:
        for max_cycles in (3, 8):
            env = gymnasium.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", **CONFIG,
                                     max_cycles=max_cycles)
            env.reset(seed=0)
            for t, action in enumerate(actions()[: 2 * max_cycles]):
                _, _, terminated, truncated, infos = env.step(action)
                # the corridor's egos cannot arrive this fast: every episode is cut at the horizon, twice
                np.testing.assert_array_equal(truncated, (t + 1) % max_cycles == 0)
                assert not terminated.any()
    assert traced[0] == 0


def test_announce_compile_speaks_before_the_first_call_only(capfd):
    compiled = jax.jit(lambda x: x + 1)
    announce_compile(compiled, "test step")
    compiled(1)
    announce_compile(compiled, "test step")
    assert capfd.readouterr().err == "resp: compiling test step (first call only, cached afterwards)...\n"
