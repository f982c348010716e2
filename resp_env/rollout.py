"""Batched rollouts of the simulator: one ``jax.lax.scan`` over time per episode, ``jax.vmap`` over environments.

Used to make synthetic datasets with ground-truth gamma (sampled gammas are recorded) and by closed-loop
simulation (``agents.policies``, ``training.simulate``, ``training.counterfactual.replay``): this is the only rollout
loop of the env. Rollouts do not auto-reset: run ``n_steps <= params.horizon`` for one episode per environment
(after the time limit every remaining agent reports ``truncated`` and no new agent arrives).

Two kinds of policy act for ONE environment (the loop vmaps them with the step); the actions are ``(N,)`` gammas
or ``(N, 2)`` accelerations, by ``params.action_mode``:

- a memoryless ``Policy``: a pure function ``policy(key, obs (N, D), state: EnvState, params) -> actions``;
- a ``StatefulPolicy``: an object (an Equinox module, so it can hold model weights) with
  ``init(state, params, recorded=None) -> carry`` and ``__call__(key, state, carry, params) -> (actions, carry)``;
  the loop threads the carry (any pytree) through the episode. One with an ``action_mode`` attribute is checked
  against ``params.action_mode``. ``recorded`` is passed through untouched (``agents.policies.History``).

A memoryless policy runs as a stateful one with the carry ``()``, so both kinds share the loop and the keys.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol, runtime_checkable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from resp_env.env import SceneSource, desired_controls, reset, step
from resp_env.env_types import EnvParams, EnvState

Policy = Callable[[jax.Array, Array, EnvState, EnvParams], Array]


@runtime_checkable
class StatefulPolicy(Protocol):
    """See the module docstring."""

    def init(self, state: EnvState, params: EnvParams, recorded: Any = None) -> Any: ...

    def __call__(self, key: jax.Array, state: EnvState, carry: Any, params: EnvParams) -> tuple[Array, Any]: ...


def sampled_gamma_policy(key: jax.Array, obs: Array, state: EnvState, params: EnvParams) -> Array:
    """``responsibility`` mode: every agent acts with the gamma drawn by the sampler (ground-truth data)."""
    return state.gamma


def desired_control_policy(key: jax.Array, obs: Array, state: EnvState, params: EnvParams) -> Array:
    """``control`` mode: every agent requests its desired policy's control (filtered with the sampled gamma)."""
    return desired_controls(state, params)


def default_policy(params: EnvParams) -> Policy:
    """The policy that reproduces the env's own behaviour in ``params.action_mode``."""
    return sampled_gamma_policy if params.action_mode == "responsibility" else desired_control_policy


class Trajectory(eqx.Module):
    """A batch of rollouts, time-major: ``T`` steps, ``B`` environments, ``N`` slots.

    - ``states (T+1, B, N, 4)``, ``present (T+1, B, N)``, ``agent_id (T+1, B, N)``, ``radii (T+1, B, N)``,
      ``route (T+1, B, N, W, 2)``: the state before each step and after the last one (index 0 = reset).
    - ``u_des, u_safe (T, B, N, 2)``, ``gamma (T, B, N)``, ``slack (T, B)``, ``min_distance (T, B)``: the filter's
      inputs and outputs at each step (``StepInfo``); ``filter_resolved, filter_fallback (T, B)``: the step's
      solve was re-solved / replaced by the filter's safe fallback; ``arrivals_held (T, B)``: candidate arrivals
      the admission rule held back at each step (``StepInfo.arrivals_held``).
    - ``rewards (T, B, N)``, ``terminated, truncated, collided, arrived, acted (T, B, N)``, ``episode_done (T, B)``.
    - ``final_states (T, B, N, 4)``: positions after each step including agents that terminated in it (the
      next ``states`` entry has already freed their slots).

    ``episode`` returns one environment's trajectory without the ``B`` axis.
    """

    states: Float[Array, "T1 B N 4"]
    present: Bool[Array, "T1 B N"]
    agent_id: Int[Array, "T1 B N"]
    radii: Float[Array, "T1 B N"]
    route: Float[Array, "T1 B N W 2"]
    u_des: Float[Array, "T B N 2"]
    u_safe: Float[Array, "T B N 2"]
    gamma: Float[Array, "T B N"]
    slack: Float[Array, "T B"]
    filter_resolved: Bool[Array, "T B"]
    filter_fallback: Bool[Array, "T B"]
    min_distance: Float[Array, "T B"]
    rewards: Float[Array, "T B N"]
    terminated: Bool[Array, "T B N"]
    truncated: Bool[Array, "T B N"]
    collided: Bool[Array, "T B N"]
    arrived: Bool[Array, "T B N"]
    acted: Bool[Array, "T B N"]
    episode_done: Bool[Array, "T B"]
    final_states: Float[Array, "T B N 4"]
    arrivals_held: Int[Array, "T B"]

    @property
    def n_steps(self) -> int:
        return self.u_safe.shape[0]

    @property
    def n_envs(self) -> int:
        return self.u_safe.shape[1]


class StepRecord(eqx.Module):
    """What the loop records at one step of one environment (``lax.scan`` stacks it over time): the state before
    the step (``states``, ``present``, ``agent_id``, ``radii``, ``route``), the filter's inputs and outputs
    (``u_des``, ``u_safe``, ``gamma``, ``slack``, ``filter_resolved``, ``filter_fallback``, ``min_distance``), the
    step's outcome (``rewards``,
    ``terminated``, ``truncated``, ``collided``, ``arrived``, ``acted``, ``episode_done``) and ``final_states``
    (positions right after the move), and ``arrivals_held``. Shapes as in ``Trajectory`` without the time axis."""

    states: Array
    present: Array
    agent_id: Array
    radii: Array
    route: Array
    u_des: Array
    u_safe: Array
    gamma: Array
    slack: Array
    filter_resolved: Array
    filter_fallback: Array
    min_distance: Array
    rewards: Array
    terminated: Array
    truncated: Array
    collided: Array
    arrived: Array
    acted: Array
    episode_done: Array
    final_states: Array
    arrivals_held: Array


def step_key_stream(episode_key: jax.Array) -> jax.Array:
    """Base of an episode's step keys: step t uses ``fold_in(step_key_stream(k), t)``, split into
    ``(policy key, env key)``. Reset consumes the episode key itself. The PettingZoo wrapper follows the same
    scheme, so an episode replays identically there (``reset(options={"key": k})``)."""
    return jax.random.fold_in(episode_key, 1)


def step_keys(stream: jax.Array, t: Array) -> tuple[jax.Array, jax.Array]:
    """THE step-key rule: ``(policy key, env key)`` of step ``t`` of the episode whose step-key stream is
    ``stream`` (``step_key_stream``). Every loop over the env (rollouts, the host wrappers, the vector env) uses
    it, so one episode key gives one episode on every face."""
    policy_key, env_key = jax.random.split(jax.random.fold_in(stream, t))
    return policy_key, env_key


def _check_steps(n_steps: int, n_envs: int = 1) -> None:
    if n_envs < 1 or n_steps < 1:
        raise ValueError(f"n_envs and n_steps must be >= 1, got {n_envs}, {n_steps}")


def _act_and_init(policy: Policy | StatefulPolicy, params: EnvParams):
    """``(init(state, recorded) -> carry, act(key, obs, state, carry) -> (actions, carry))`` of either kind."""
    if not isinstance(policy, StatefulPolicy):
        return (lambda state, recorded: ()), (lambda k, obs, state, carry: (policy(k, obs, state, params), carry))
    mode = getattr(policy, "action_mode", None)
    if mode is not None and mode != params.action_mode:
        raise ValueError(f"{type(policy).__name__} acts in {mode!r} mode; params.action_mode is "
                         f"{params.action_mode!r}")
    return (lambda state, recorded: policy.init(state, params, recorded)), \
        (lambda k, obs, state, carry: policy(k, state, carry, params))


def _start(env_key: jax.Array, params: EnvParams, scenario: SceneSource, init, recorded: Any):
    """The loop's initial ``(state, obs, carry)`` of one episode and its step-key stream."""
    state, obs = reset(env_key, params, scenario)
    return (state, obs, init(state, recorded)), step_key_stream(env_key)


def _advance(loop, stream: jax.Array, t: Array, params: EnvParams, act):
    """One step of one environment: ``(loop, StepRecord)``."""
    s, o, c = loop
    k_policy, k_step = step_keys(stream, t)
    actions, c = act(k_policy, o, s, c)
    s_next, o_next, rewards, terminated, truncated, info = step(k_step, s, actions, params)
    record = StepRecord(
        states=s.states, present=s.present, agent_id=s.agent_id, radii=s.radii, route=s.route, u_des=info.u_des,
        u_safe=info.u_safe, gamma=info.gamma, slack=info.slack, filter_resolved=info.filter_resolved,
        filter_fallback=info.filter_fallback, min_distance=info.min_distance, rewards=rewards,
        terminated=terminated, truncated=truncated, collided=info.collided, arrived=info.arrived, acted=info.acted,
        episode_done=info.episode_done, final_states=_positions_after(s, info, s_next),
        arrivals_held=info.arrivals_held,
    )
    return (s_next, o_next, c), record


def _positions_after(before: EnvState, info, after: EnvState) -> Array:
    """States right after the move: the next state's rows for slots that acted (spawned slots keep the old)."""
    return jnp.where(info.acted[..., None], after.states, before.states)


def _scan(advance, loop, streams, n_steps: int) -> tuple[EnvState, Trajectory]:
    """THE rollout loop: ``advance`` (one environment's step, or a vmap of it over a batch) scanned over time."""
    (final, _, _), out = jax.lax.scan(lambda carry, t: advance(carry, streams, t), loop, jnp.arange(n_steps))
    # The state fields get the final state appended (T + 1 entries); the others are per step (T entries).
    fields = {f.name: getattr(out, f.name) for f in dataclasses.fields(StepRecord)}
    for name in ("states", "present", "agent_id", "radii", "route"):
        fields[name] = jnp.concatenate([fields[name], getattr(final, name)[None]], axis=0)
    return final, Trajectory(**fields)


def episode(
    env_key: jax.Array,
    params: EnvParams,
    scenario: SceneSource,
    policy: Policy | StatefulPolicy | None,
    n_steps: int,
    recorded: Any = None,
) -> tuple[EnvState, Trajectory]:
    """One episode of ``n_steps`` from ``reset(env_key, params, scenario)``: the final state and a ``Trajectory``
    without the batch axis (``(T+1, N, ...)`` / ``(T, N, ...)``). Step keys follow ``step_key_stream``.

    ``policy=None`` uses ``default_policy(params)``; ``recorded`` goes to a stateful policy's ``init``.
    """
    _check_steps(n_steps)
    init, act = _act_and_init(default_policy(params) if policy is None else policy, params)
    loop, stream = _start(env_key, params, scenario, init, recorded)
    return _scan(lambda c, k, t: _advance(c, k, t, params, act), loop, stream, n_steps)


def rollout_episodes(
    env_keys: jax.Array,
    params: EnvParams,
    scenario: SceneSource,
    policy: Policy | StatefulPolicy | None,
    n_steps: int,
) -> tuple[EnvState, Trajectory]:
    """``episode`` for each of ``env_keys (B,)`` (the step vmapped inside one scan over time): final states
    ``(B, ...)`` and a time-major ``(T, B, ...)`` ``Trajectory``. Jit with params, scenario, n_steps static
    (``eqx.filter_jit`` for a policy holding arrays)."""
    _check_steps(n_steps)
    init, act = _act_and_init(default_policy(params) if policy is None else policy, params)
    loop, streams = jax.vmap(lambda k: _start(k, params, scenario, init, None))(env_keys)
    batched = jax.vmap(lambda c, k, t: _advance(c, k, t, params, act), in_axes=(0, 0, None))
    return _scan(batched, loop, streams, n_steps)


def rollout(
    key: jax.Array,
    params: EnvParams,
    scenario: SceneSource,
    policy: Policy | StatefulPolicy | None,
    n_envs: int,
    n_steps: int,
) -> tuple[EnvState, Trajectory]:
    """Roll out ``n_envs`` independent episodes for ``n_steps``; returns ``(final_state, trajectory)``.

    Environment b's episode key is ``jax.random.split(key, n_envs)[b]`` (see ``step_key_stream``), so a given
    key always gives the same batch. ``policy`` is memoryless or stateful (module docstring); ``None`` uses
    ``default_policy(params)``. ``scenario`` may also be one ``Scene`` (shared by all).
    Jit with ``params``, ``scenario``, ``policy``, ``n_envs``, ``n_steps`` static (``rollout_jit``).
    """
    _check_steps(n_steps, n_envs)
    return rollout_episodes(jax.random.split(key, n_envs), params, scenario, policy, n_steps)


def replay_worlds(
    key: jax.Array,
    params: EnvParams,
    scenes: Any,
    policy_of: Callable[[Any], Policy | StatefulPolicy],
    world: Any,
    n_steps: int,
    recorded: Any = None,
) -> Trajectory:
    """Replays of a flat batch of B worlds, THE batched-replay entry point (counterfactuals, replays of recorded
    scenes): world b starts from ``reset`` of scene b (``scenes``: a ``Scene`` with leading axis B; ``recorded``,
    leading B or ``None``, goes to a stateful policy's ``init``) and acts with ``policy_of(world[b])`` (``world``:
    any pytree with leading axis B, e.g. each world's gamma change). Every world runs on ``key``, so two worlds of
    one scene differ only by what ``world`` changes: the same noise, another policy. The step is vmapped inside ONE
    scan over time (a vmap of a scan would re-batch the scan's body until its carry's batching settles: several
    times the trace). Returns a time-major ``Trajectory`` ``(T, B, ...)``. Jit with ``params``, ``policy_of`` and
    ``n_steps`` static (``eqx.filter_jit``)."""
    _check_steps(n_steps)

    def start(scene, rec, w):
        init, _ = _act_and_init(policy_of(w), params)
        return _start(key, params, scene, init, rec)

    def advance(loop, stream, t, w):
        _, act = _act_and_init(policy_of(w), params)
        return _advance(loop, stream, t, params, act)

    loop, streams = jax.vmap(start)(scenes, recorded, world)
    batched = jax.vmap(advance, in_axes=(0, 0, None, 0))
    return _scan(lambda carry, stream, t: batched(carry, stream, t, world), loop, streams, n_steps)[1]


rollout_jit = jax.jit(rollout, static_argnames=("params", "scenario", "policy", "n_envs", "n_steps"))
"""``rollout`` compiled once per (params, scenario, policy, n_envs, n_steps)."""

rollout_episodes_jit = eqx.filter_jit(rollout_episodes)
"""``rollout_episodes`` compiled once per (number of keys, params, scenario, policy, n_steps); a policy may hold
arrays (an Equinox module): they are traced, so new weights or gammas compile nothing."""


def rollout_in_chunks(
    key: jax.Array,
    params: EnvParams,
    scenario: SceneSource,
    policy: Policy | StatefulPolicy | None,
    n_envs: int,
    n_steps: int,
    chunk: int,
) -> tuple[EnvState, Trajectory]:
    """``rollout(key, ..., n_envs, n_steps)``'s episodes (environment b's key is ``jax.random.split(key,
    n_envs)[b]``), run ``chunk`` environments at a time by ONE compiled program (``rollout_episodes_jit`` on
    ``chunk`` keys; the last chunk is padded with repeats of its last key and cut).

    Why: the batch size is part of a compiled program, so 1,000 episodes in one batch compile a program of their
    own; in chunks, any number of episodes reuses the program of ``chunk`` (compiled once, or loaded from the
    persistent cache), and memory stays that of one chunk. Returns what ``rollout`` returns: final states
    ``(n_envs, ...)`` and a time-major ``(T, n_envs, ...)`` trajectory (per-environment results equal ``rollout``'s
    up to float32 rounding: the same keys, the same step)."""
    _check_steps(n_steps, n_envs)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    keys = jax.random.split(key, n_envs)
    pad = -n_envs % chunk
    if pad:
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
    finals, trajectories = [], []
    for start in range(0, n_envs + pad, chunk):
        final, trajectory = rollout_episodes_jit(keys[start:start + chunk], params, scenario, policy, n_steps)
        finals.append(final)
        trajectories.append(trajectory)
    final = jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves, axis=0)[:n_envs], *finals)
    trajectory = jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves, axis=1)[:, :n_envs], *trajectories)
    return final, trajectory
