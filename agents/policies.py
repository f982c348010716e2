"""Policies that act in the simulator (``resp_env.env``; closed loop through ``resp_env.rollout``).

One protocol (``Policy``): a policy is an Equinox module with

- ``action_mode``: the ``EnvParams.action_mode`` its actions are for (``"responsibility"``: gammas ``(N,)``;
  ``"control"``: world-frame accelerations ``(N, 2)``);
- ``init(state, params, recorded=None) -> carry``: its initial state (a pytree; ``()`` for memoryless policies).
  ``recorded`` is an optional ``History`` of the steps *before* the episode's first state (a recorded scene);
- ``__call__(key, state, carry, params) -> (actions, carry)``: a pure, jit- and vmap-able function of ONE
  environment's ``EnvState`` and a PRNG key;
- ``filter_params``: the ``FilterParams`` its actions are meant for, whole (a learned policy's: the checkpoint's
  ``config.filter``, the filter it was trained with), or ``None`` (any filter: the env's). Every closed-loop
  consumer builds the env with ``policy.filter_params or <its default filter>``;
- ``desired``: the ``resp_env.desired.DesiredPolicy`` it acts through (a learned policy's: the checkpoint's, the
  desired policy it was trained with), or ``None`` (any: the env's). Consumers build the env's
  ``EnvParams.desired`` from it the same way.

Policies here:

- ``DesiredControlPolicy`` (control mode): every agent requests its desired control; the env filters it with the
  sampled gamma (``EnvState.gamma``).
- ``FixedGammaPolicy`` (responsibility mode): every agent acts with the same gamma.
- ``ResponsibilityCVAEPolicy`` (responsibility mode): a trained responsibility CVAE (``agents.mlp_cvae`` or
  ``agents.transformer_cvae``). Every agent runs the model on what it sees: itself in slot 0 and its
  ``n_slots - 1`` nearest neighbours, over the last ``history_steps`` steps kept in the carry (a ``History``).
  Each step z is drawn from the prior, decoded to gamma, and the agent uses its own (slot 0) gamma (or, with
  ``joint=True``, one scene of all agents gives everyone's gamma: counterfactuals of recorded scenes). The scene
  sample is built with ``resp_env.features.observe_scene`` (the data pipeline's function), with ``u_des``
  replaced by the env's desired control rotated into the ego frame, since that is what the filter projects.
- ``DirectControlPolicy`` (control mode): the direct-u transformer baseline; each agent's slot-0 control from a
  prior draw, rotated back to the world frame.
- ``GammaOverride``: a responsibility policy with some agents' gamma replaced (counterfactuals).

``load_policy("desired" | "fixed:VALUE" | CHECKPOINT)`` builds one by name. Every policy here is a
``resp_env.rollout.StatefulPolicy``: run it closed loop with ``resp_env.rollout`` (``rollout``,
``rollout_episodes``, ``episode``), the env's one rollout loop, which threads the carry. ``env_policy`` turns a
memoryless one into the core's plain ``(key, obs, state, params) -> actions`` function.
"""

from __future__ import annotations

import abc

import dataclasses
from typing import Any, ClassVar, Protocol

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from agents.checkpoint import load_run_model
from agents.model import ResponsibilityModel
from resp_env.desired import DesiredPolicy
from resp_env.env import desired_controls
from resp_env.env_routes import target_heading
from resp_env.env_types import EnvParams, EnvState
from resp_env.filter import FilterParams
from resp_env.features import nearest_slots, observe_scene, rotate, step_heading
from resp_env.rollout import StatefulPolicy
from resp_env.sample import SceneSample

DEFAULT_SLOTS = 6  # agents per ego scene for the transformer (the data pipeline's default n_max)


class Policy(StatefulPolicy, Protocol):
    """See the module docstring (a ``resp_env.rollout.StatefulPolicy`` that names its action mode)."""

    action_mode: str
    filter_params: FilterParams | None
    desired: DesiredPolicy | None

    def init(self, state: EnvState, params: EnvParams, recorded: "History | None" = None) -> Any: ...

    def __call__(self, key: jax.Array, state: EnvState, carry: Any, params: EnvParams) -> tuple[Array, Any]: ...


class History(eqx.Module):
    """A window of world-frame observations per env slot (what a sequence model conditions on).

    - ``states (T, N, 4)``: ``[px, py, vx, vy]``; ``heading (T, N)``: yaw (rad); ``mask (T, N)``: observed.
    - ``agent_type (N,)``: 0 vehicle, 1 pedestrian/bicycle; ``agent_id (N,)``: whose history each slot holds
      (a slot reused by a new agent forgets the previous agent's past).
    """

    states: Float[Array, "T N 4"]
    heading: Float[Array, "T N"]
    mask: Bool[Array, "T N"]
    agent_type: Int[Array, "N"]
    agent_id: Int[Array, "N"]

    @property
    def n_steps(self) -> int:
        return self.mask.shape[-2]


def empty_history(state: EnvState, n_steps: int) -> History:
    """A window of ``n_steps`` unobserved steps for the agents of ``state``."""
    n = state.states.shape[0]
    return History(
        states=jnp.zeros((n_steps, n, 4), state.states.dtype),
        heading=jnp.zeros((n_steps, n), state.states.dtype),
        mask=jnp.zeros((n_steps, n), bool),
        agent_type=jnp.zeros(n, jnp.int32),
        agent_id=state.agent_id,
    )


def fit_history(recorded: History, n_steps: int) -> History:
    """The last ``n_steps`` steps of ``recorded`` (padded at the front with unobserved steps if shorter)."""
    have = recorded.n_steps
    if have >= n_steps:
        take = lambda x: x[have - n_steps :]  # noqa: E731
    else:
        pad = n_steps - have
        take = lambda x: jnp.concatenate([jnp.zeros((pad,) + x.shape[1:], x.dtype), x])  # noqa: E731
    return History(
        states=take(jnp.asarray(recorded.states)),
        heading=take(jnp.asarray(recorded.heading)),
        mask=take(jnp.asarray(recorded.mask, bool)),
        agent_type=jnp.asarray(recorded.agent_type, jnp.int32),
        agent_id=jnp.asarray(recorded.agent_id, jnp.int32),
    )


def push_history(history: History, state: EnvState) -> History:
    """Shift the window by one step and append ``state``. The heading follows the velocity, held below
    ``HEADING_MIN_SPEED``; an agent with no held heading (new, or slow since it appeared) faces along its route."""
    same = history.agent_id == state.agent_id
    mask = history.mask & same[None, :]
    route_heading = target_heading(state.states[:, :2], state.route, state.target_index)
    heading = step_heading(state.states[:, 2:], jnp.where(mask[-1], history.heading[-1], route_heading))
    return History(
        states=jnp.concatenate([history.states[1:], state.states[None]], axis=0),
        heading=jnp.concatenate([history.heading[1:], heading[None].astype(history.heading.dtype)], axis=0),
        mask=jnp.concatenate([mask[1:], state.present[None]], axis=0),
        agent_type=jnp.where(same, history.agent_type, 0),
        agent_id=state.agent_id,
    )


def ego_samples(
    history: History, state: EnvState, params: EnvParams, n_slots: int, egos: Int[Array, "E"] | None = None
) -> tuple[SceneSample, Int[Array, "E M"]]:
    """Scenes seen by ``egos (E,)`` (default: every slot): a ``SceneSample`` with a leading ego axis ``(E, ...)`` of
    ``n_slots`` slots each (the ego in slot 0, its nearest present agents after it), from a window that already
    ends at ``state``; also the env slot of each sample slot ``(E, M)`` (-1 empty).

    ``u_des`` is the env's desired control in each ego frame (``desired_controls``); rows of absent egos are junk
    and must be masked by the caller with ``state.present``.
    """
    n = state.states.shape[0]
    egos = jnp.arange(n) if egos is None else egos
    slots = nearest_slots(state.states[:, :2], state.present, egos, n_slots)  # (E, M)
    valid = slots >= 0
    idx = jnp.maximum(slots, 0)
    states = jnp.moveaxis(history.states[:, idx], 1, 0)  # (E, T, M, 4)
    heading = jnp.moveaxis(history.heading[:, idx], 1, 0)
    mask = jnp.moveaxis(history.mask[:, idx], 1, 0) & valid[:, None, :]
    sample = observe_scene(
        states,
        heading,
        mask,
        jnp.where(valid, history.agent_type[idx], 0),
        jnp.where(valid, state.radii[idx], 0.0),
        desired=params.desired,
        desired_speed=state.desired_speed[egos],
        dt=params.dt,
    )
    u_des_world = desired_controls(state, params)[idx]  # (E, M, 2)
    u_des = rotate(u_des_world, -sample.ego_yaw[:, None])
    return dataclasses.replace(sample, u_des=jnp.where(sample.present[..., None], u_des, 0.0)), slots


# -- memoryless policies -----------------------------------------------------------------------------------------
class DesiredControlPolicy(eqx.Module):
    """Control mode: every agent requests its desired control (filtered with the env's sampled gamma)."""

    action_mode: ClassVar[str] = "control"
    filter_params: ClassVar[None] = None
    desired: ClassVar[None] = None

    def init(self, state: EnvState, params: EnvParams, recorded: History | None = None) -> tuple:
        return ()

    def __call__(self, key: jax.Array, state: EnvState, carry: tuple, params: EnvParams) -> tuple[Array, tuple]:
        return desired_controls(state, params), carry


class FixedGammaPolicy(eqx.Module):
    """Responsibility mode: every agent acts with ``gamma``."""

    gamma: float = eqx.field(static=True, default=1.0)
    action_mode: ClassVar[str] = "responsibility"
    filter_params: ClassVar[None] = None
    desired: ClassVar[None] = None

    def init(self, state: EnvState, params: EnvParams, recorded: History | None = None) -> tuple:
        return ()

    def __call__(self, key: jax.Array, state: EnvState, carry: tuple, params: EnvParams) -> tuple[Array, tuple]:
        return jnp.full(state.present.shape, self.gamma, state.states.dtype), carry


# -- learned policies ------------------------------------------------------------------------------------------
class _SequencePolicy(eqx.Module):
    """Shared carry handling of the learned policies: a ``History`` window of ``history_steps``."""

    @abc.abstractmethod
    def history_steps(self) -> int:
        """Steps of history the wrapped model conditions on."""

    @property
    def filter_params(self) -> FilterParams:
        """The checkpoint's filter, whole (``ResponsibilityModel.filter_params``)."""
        return self.model.filter_params

    @property
    def desired(self) -> DesiredPolicy:
        """The checkpoint's desired policy, whole (``ResponsibilityModel.desired``)."""
        return self.model.desired

    def init(self, state: EnvState, params: EnvParams, recorded: History | None = None) -> History:
        if recorded is None:
            return empty_history(state, self.history_steps())
        return fit_history(recorded, self.history_steps())

    def samples(self, state: EnvState, carry: History, params: EnvParams, egos=None):
        """``(samples (E, ...), slots (E, M), window)``: the ego scenes after appending ``state`` to the carry."""
        window = push_history(carry, state)
        n_slots = state.states.shape[0] if egos is not None else self.n_slots
        samples, slots = ego_samples(window, state, params, n_slots, egos)
        return samples, slots, window


class ResponsibilityCVAEPolicy(_SequencePolicy):
    """Responsibility mode: gamma from a responsibility CVAE (one prior draw per step).

    ``joint=False`` (decentralised): every agent runs the model on its own scene (``n_slots`` slots) and uses its
    slot-0 gamma. ``joint=True``: one scene of all env slots seen from the first present slot, and one draw gives
    every agent's gamma, as the model was trained on recorded scenes (a replayed recorded scene *is* such a
    sample; N times cheaper). For the MLP CVAE in joint mode the env must have its ``n_agents`` slots.
    """

    model: ResponsibilityModel
    n_slots: int = eqx.field(static=True, default=DEFAULT_SLOTS)
    joint: bool = eqx.field(static=True, default=False)
    action_mode: ClassVar[str] = "responsibility"

    def __check_init__(self):
        if not self.model.predicts_gamma:
            raise ValueError(f"a direct-u {type(self.model).__name__} predicts controls, not gamma: use DirectControlPolicy")
        slots = self.model.fixed_slots
        if slots is not None and self.n_slots != slots:
            raise ValueError(f"the {type(self.model).__name__} has {slots} agent slots; n_slots is {self.n_slots}")

    def history_steps(self) -> int:
        return self.model.history_steps

    def _gamma(self, key, state, carry, params, control, posterior):
        n = state.present.shape[0]
        egos = jnp.argmax(state.present)[None] if self.joint else None
        samples, slots, window = self.samples(state, carry, params, egos)
        if control is not None:
            observed = rotate(control[jnp.maximum(slots, 0)], -samples.ego_yaw[:, None])
            samples = dataclasses.replace(samples, u=jnp.where(samples.present[..., None], observed, 0.0))
        if self.joint:
            scene_gamma = self.model.sample_gamma(key, jax.tree_util.tree_map(lambda x: x[0], samples), posterior)
            target = jnp.where(slots[0] >= 0, slots[0], n)  # empty sample slots are dropped
            gamma = jnp.ones(n, scene_gamma.dtype).at[target].set(scene_gamma, mode="drop")
        else:
            keys = jax.random.split(key, n)
            gamma = jax.vmap(lambda s, k: self.model.sample_gamma(k, s, posterior)[0])(samples, keys)
        return jnp.where(state.present, gamma, 1.0).astype(state.states.dtype), window

    def __call__(self, key: jax.Array, state: EnvState, carry: History, params: EnvParams) -> tuple[Array, History]:
        return self._gamma(key, state, carry, params, None, posterior=False)

    def posterior_gamma(
        self, key: jax.Array, state: EnvState, carry: History, params: EnvParams, control: Float[Array, "N 2"]
    ) -> Float[Array, "N"]:
        """Each agent's gamma drawn from the posterior q(z | s, u) given the observed world-frame ``control``
        of every slot at ``state`` (what the agents really did)."""
        return self._gamma(key, state, carry, params, control, posterior=True)[0]


class DirectControlPolicy(_SequencePolicy):
    """Control mode: a direct-u model (the transformer baseline): each agent's slot-0 control of a prior draw."""

    model: ResponsibilityModel
    n_slots: int = eqx.field(static=True, default=DEFAULT_SLOTS)
    action_mode: ClassVar[str] = "control"

    def __check_init__(self):
        if self.model.predicts_gamma:
            raise ValueError("DirectControlPolicy needs a direct-u checkpoint (a transformer trained with direct_u)")

    def history_steps(self) -> int:
        return self.model.history_steps

    def __call__(self, key: jax.Array, state: EnvState, carry: History, params: EnvParams) -> tuple[Array, History]:
        samples, _, window = self.samples(state, carry, params)
        keys = jax.random.split(key, state.present.shape[0])
        u_local = jax.vmap(lambda s, k: self.model.sample(k, s, 1).u_hat[0, 0])(samples, keys)
        u_world = rotate(u_local, samples.ego_yaw)
        return jnp.where(state.present[:, None], u_world, 0.0).astype(state.states.dtype), window


class GammaOverride(eqx.Module):
    """``base`` (a responsibility policy) with the gamma of slots ``mask (N,)`` replaced by ``value (N,)``.

    The base policy still runs for every agent with the same keys, so an all-False mask reproduces it exactly.
    """

    base: Any
    mask: Bool[Array, "N"]
    value: Float[Array, "N"]

    def __check_init__(self):
        if self.base.action_mode != "responsibility":
            raise ValueError(f"gamma can only be overridden for a responsibility policy, not {type(self.base).__name__}")

    @property
    def action_mode(self) -> str:
        return "responsibility"

    @property
    def filter_params(self) -> FilterParams | None:
        return self.base.filter_params

    @property
    def desired(self) -> DesiredPolicy | None:
        return self.base.desired

    def init(self, state: EnvState, params: EnvParams, recorded: History | None = None) -> Any:
        return self.base.init(state, params, recorded)

    def __call__(self, key: jax.Array, state: EnvState, carry: Any, params: EnvParams) -> tuple[Array, Any]:
        gamma, carry = self.base(key, state, carry, params)
        return jnp.where(self.mask, self.value.astype(gamma.dtype), gamma), carry


# -- construction ----------------------------------------------------------------------------------------------
def policy_from_model(model: Any, n_slots: int = DEFAULT_SLOTS, joint: bool = False) -> Policy:
    """The policy a loaded model defines: direct-u transformer -> ``DirectControlPolicy``, else responsibility
    (``joint`` as in ``ResponsibilityCVAEPolicy``)."""
    if not isinstance(model, ResponsibilityModel):
        raise ValueError(f"no policy for a model of type {type(model).__name__}")
    if not model.predicts_gamma:
        return DirectControlPolicy(model, n_slots)
    return ResponsibilityCVAEPolicy(model, model.fixed_slots or n_slots, joint)


def load_policy(spec: str, n_slots: int = DEFAULT_SLOTS, joint: bool = False) -> Policy:
    """``"desired"``, ``"fixed:VALUE"``, a training run folder (its ``model``) or a checkpoint stem written by
    ``agents.checkpoint.save_model``."""
    if spec == "desired":
        return DesiredControlPolicy()
    if spec.startswith("fixed:"):
        text = spec.partition(":")[2]
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--policy fixed:VALUE needs a number, got {text!r}") from None
        if not jnp.isfinite(value):
            raise ValueError(f"--policy fixed:VALUE needs a finite number, got {text!r}")
        return FixedGammaPolicy(value)
    return policy_from_model(load_run_model(spec), n_slots, joint)


def env_policy(policy: Policy):
    """A memoryless policy as the env core's ``resp_env.rollout`` policy ``(key, obs, state, params) -> actions``."""
    if not isinstance(policy, (DesiredControlPolicy, FixedGammaPolicy)):
        raise ValueError(f"{type(policy).__name__} carries state: pass it to resp_env.rollout.rollout as it is")
    return lambda key, obs, state, params: policy(key, state, (), params)[0]


__all__ = [
    "Policy", "History", "empty_history", "fit_history", "push_history", "ego_samples",
    "DesiredControlPolicy", "FixedGammaPolicy", "ResponsibilityCVAEPolicy", "DirectControlPolicy", "GammaOverride",
    "policy_from_model", "load_policy", "env_policy", "DEFAULT_SLOTS",
]
