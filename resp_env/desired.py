"""Desired-control policies u_des, shared by the simulator and the data pipeline.

The desired policy defines what "deviation" means for the responsibility filter, so it is a recorded choice of
every dataset, run and env. ``DesiredPolicy`` is the one object that names it: the policy's name, its gain and,
where the policy has them, the road profile (``free_flow``) or the learned model (``learned``, a ``resp train
desired`` run) it was fitted with. ``EnvParams.desired``, a loaded model's ``model.desired``, the data pipeline,
the rollouts and the counterfactual replays all hold and call one. The named policies below are pure functions
of the agents' states and a ``DesiredContext``; they broadcast over leading axes.

Shapes: ``states (..., N, 4)`` with rows ``[px, py, vx, vy]``; every context field is ``(..., N)`` or
``(..., N, 2)``; output ``(..., N, 2)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from resp_env.env_routes import lane_heading
from resp_env.names import DESIRED_POLICIES  # the one spelling of the names

if TYPE_CHECKING:  # free_flow.py imports features.py, which imports this module
    from resp_env.free_flow import FreeFlowProfile

# Yaw rates beyond this (rad/s) are clipped in ``free_flow``: the recorded yaw of a near-stationary car is noisy.
FREE_FLOW_MAX_YAW_RATE = 0.8


class DesiredContext(eqx.Module):
    """What a desired policy may know beyond the current state.

    - ``desired_speed (..., N)``: target speed for ``linear_feedback`` / ``free_flow`` (m/s).
    - ``heading (..., N)``: direction (rad) the agent wants to travel (its route tangent, or its yaw).
    - ``recent_accel (..., N, 2)``: its recent acceleration, for ``constant_acceleration``.
    - ``yaw_rate (..., N)``: its recent yaw rate (rad/s), for ``constant_turn_rate``.
    """

    desired_speed: Float[Array, "... N"]
    heading: Float[Array, "... N"]
    recent_accel: Float[Array, "... N 2"]
    yaw_rate: Float[Array, "... N"]

    @staticmethod
    def from_states(states: Float[Array, "... N 4"], desired_speed: float | Array) -> "DesiredContext":
        """Context for agents with no history: heading along velocity, no recent acceleration or turning."""
        heading = jnp.arctan2(states[..., 3], states[..., 2])
        zeros = jnp.zeros(states.shape[:-1], states.dtype)
        return DesiredContext(
            desired_speed=jnp.broadcast_to(jnp.asarray(desired_speed, states.dtype), zeros.shape),
            heading=heading,
            recent_accel=jnp.zeros(states.shape[:-1] + (2,), states.dtype),
            yaw_rate=zeros,
        )


def linear_feedback(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """The paper's policy: ``u = k (v_des * [cos heading, sin heading] - v)``, k in 1/s."""
    direction = jnp.stack([jnp.cos(ctx.heading), jnp.sin(ctx.heading)], axis=-1)
    return gain * (ctx.desired_speed[..., None] * direction - states[..., 2:])


def constant_velocity(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """``u = 0``."""
    return jnp.zeros_like(states[..., 2:])


def constant_acceleration(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """Keep the recent acceleration."""
    return ctx.recent_accel.astype(states.dtype)


def constant_turn_rate(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """Constant turn rate and speed: the centripetal acceleration ``omega x v = omega [-vy, vx]``."""
    vel = states[..., 2:]
    return ctx.yaw_rate[..., None] * jnp.stack([-vel[..., 1], vel[..., 0]], axis=-1)


def free_flow(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """What the agent would do with the road to itself: track the free-flow speed of the road at its position
    (``ctx.desired_speed``, from a ``resp_env.free_flow.FreeFlowProfile``) along its heading, and keep turning at
    its current yaw rate: ``u = k (v_free [cos psi, sin psi] - v) + omega [-vy, vx]`` (omega clipped to
    ``FREE_FLOW_MAX_YAW_RATE``). It never reads ``recent_accel``: its own braking is not part of u_des."""
    omega = jnp.clip(ctx.yaw_rate, -FREE_FLOW_MAX_YAW_RATE, FREE_FLOW_MAX_YAW_RATE)
    vel = states[..., 2:]
    return linear_feedback(states, ctx, gain) + omega[..., None] * jnp.stack([-vel[..., 1], vel[..., 0]], axis=-1)


def lane_following(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """Follow the agent's route: linear feedback ``k (v_des [cos psi, sin psi] - v)`` with ``psi`` the pure-pursuit
    heading towards a point ahead on its path (``resp_env.env_routes.lane_heading``, put into ``ctx.heading`` by
    ``DesiredPolicy.path_heading``) and ``v_des`` the road's free-flow speed where the policy has a profile."""
    return linear_feedback(states, ctx, gain)


_POLICIES: dict[str, Callable[..., Array]] = {
    "linear_feedback": linear_feedback,
    "constant_velocity": constant_velocity,
    "constant_acceleration": constant_acceleration,
    "constant_turn_rate": constant_turn_rate,
    "free_flow": free_flow,
    "lane_following": lane_following,
}
PATH_FOLLOWING = ("lane_following",)  # policies whose heading comes from the agent's path
ROAD_PROFILE = ("free_flow", "lane_following")  # policies that may hold a road profile


def desired_control(name: str, states: Array, ctx: DesiredContext, gain: float = 0.5) -> Float[Array, "... N 2"]:
    """Dispatch a desired policy by name (resolved at trace time)."""
    try:
        policy = _POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown desired policy {name!r}; choose one of {', '.join(DESIRED_POLICIES)}") from None
    return policy(states, ctx, gain)


LEARNED = "learned"  # DesiredPolicy.name of a learned model's policy (its spec is ``learned:RUN``)


class _Held:
    """A learned model held as one opaque static value: a static field holding arrays directly would be flagged
    (and flattened) by equinox, while the policy means the weights as constants of every program it is traced
    into. Calls and attributes go to the model."""

    def __init__(self, model):
        self.model = model

    def __call__(self, *args):
        return self.model(*args)

    def __getattr__(self, name):
        return getattr(self.model, name)


class DesiredPolicy(eqx.Module):
    """The desired policy u_des of a dataset, run or env: one object, called on the agents' states and context.

    - ``name``: a ``resp_env.desired`` policy (``DESIRED_POLICIES``) or ``"learned"``.
    - ``gain``: the feedback gain k (1/s) of ``linear_feedback`` / ``free_flow``.
    - ``profile``: the ``resp_env.free_flow.FreeFlowProfile`` of a ``free_flow`` policy (the road it was fitted on),
      else ``None``. With one, ``road_speed`` answers each agent's target speed from its world position; without
      one, the context's ``desired_speed`` is used as given.
    - ``learned``: the model of a ``learned`` policy, a callable ``(history (T, N, 6), history_mask (T, N),
      recent_accel (N, 2)) -> u (N, 2)`` with ``history_steps`` and ``recent_window`` (the steps its recent
      acceleration is measured over; ``agents.desired_model.DesiredModel``); ``source``
      is its spec ``learned:RUN`` (what a record stores, and what identifies it).

    Static and hashable (by name, gain, the profile's content and the learned model's source), so a module that
    holds one (``EnvParams``) stays a valid static jit argument.
    """

    name: str = eqx.field(static=True, default="linear_feedback")
    gain: float = eqx.field(static=True, default=0.5)
    profile: FreeFlowProfile | None = eqx.field(static=True, default=None)
    learned: Any = eqx.field(static=True, default=None)
    source: str | None = eqx.field(static=True, default=None)

    def __post_init__(self):
        if self.learned is not None and not isinstance(self.learned, _Held):
            self.learned = _Held(self.learned)

    def __check_init__(self):
        if self.name == LEARNED:
            if self.learned is None:
                raise ValueError("a learned desired policy needs its model (agents.desired_model.desired_policy)")
        elif self.name not in DESIRED_POLICIES:
            raise ValueError(f"unknown desired policy {self.name!r}; choose one of {', '.join(DESIRED_POLICIES)} "
                             f"or learned:RUN")
        if self.profile is not None and self.name not in ROAD_PROFILE:
            raise ValueError(f"a road profile belongs to the {' / '.join(ROAD_PROFILE)} policies, not {self.name!r}")

    def _identity(self) -> tuple:
        learned = None if self.learned is None else (self.source or id(self.learned.model))
        return (self.name, float(self.gain), self.profile, learned)

    def __eq__(self, other) -> bool:
        return isinstance(other, DesiredPolicy) and self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())

    @property
    def spec(self) -> str:
        """The policy's name as a flag or a record writes it (``learned:RUN`` for a learned one)."""
        return self.source if self.name == LEARNED and self.source else self.name

    @property
    def history_steps(self) -> int:
        """Steps of the agent's own history the policy reads (0: only the current state and context)."""
        return 0 if self.learned is None else int(self.learned.history_steps)

    @property
    def follows_path(self) -> bool:
        """Whether its heading is the pursuit of the agent's path (``path_heading``) rather than the context's."""
        return self.name in PATH_FOLLOWING

    def path_heading(self, position: Float[Array, "... N 2"], speed: Float[Array, "... N"],
                     paths: Float[Array, "... N W 2"] | None, path_mask: Array | None,
                     fallback: Float[Array, "... N"]) -> Float[Array, "... N"]:
        """``ctx.heading`` for this policy: the pure pursuit of each agent's path (``lane_heading``) for a
        path-following policy given paths, else ``fallback``."""
        if not self.follows_path or paths is None:
            return fallback
        mask = jnp.ones(paths.shape[:-1], bool) if path_mask is None else path_mask
        return lane_heading(position, speed, paths, mask, fallback)

    def without_profile(self) -> "DesiredPolicy":
        """The same policy with the context's target speeds used as given (a frame that is not the profile's
        world, or speeds looked up once beforehand)."""
        return DesiredPolicy(self.name, self.gain, learned=self.learned, source=self.source)

    def road_speed(self, world_xy: Float[Array, "... N 2"], world_heading: Float[Array, "... N"],
                   speed: Float[Array, "... N"], yaw_rate: Float[Array, "... N"],
                   fallback: Float[Array, "... N"]) -> Float[Array, "... N"]:
        """Each agent's target speed (m/s): the profile's free-flow speed at its world position and heading
        (``FreeFlowProfile.desired_speed``) where the policy has a profile, else ``fallback``."""
        if self.profile is None:
            return fallback
        looked_up = self.profile.desired_speed(world_xy, world_heading, speed, yaw_rate)
        return jnp.asarray(looked_up).astype(jnp.asarray(fallback).dtype)

    def __call__(self, states: Float[Array, "... N 4"], ctx: DesiredContext,
                 history: Float[Array, "T N 6"] | None = None,
                 history_mask: Array | None = None) -> Float[Array, "... N 2"]:
        """u_des ``(..., N, 2)`` of agents at ``states`` with context ``ctx``. A learned policy reads each agent's
        own ``history (..., T, N, 6)`` rows ``[type, x, y, vx, vy, psi]`` and ``history_mask (..., T, N)`` in the
        frame of ``states`` and needs both."""
        if self.learned is None:
            return desired_control(self.name, states, ctx, self.gain)
        if history is None or history_mask is None:
            raise ValueError(f"the learned desired policy {self.spec!r} needs each agent's history")
        history, history_mask = jnp.asarray(history), jnp.asarray(history_mask, bool)
        accel = jnp.asarray(ctx.recent_accel)
        lead = history.shape[:-3]
        flat = lambda x: x.reshape((-1,) + x.shape[len(lead):])  # noqa: E731  (one scene per row)
        u = jax.vmap(self.learned)(flat(history), flat(history_mask), flat(accel))
        return u.reshape(lead + u.shape[1:]).astype(jnp.asarray(states).dtype)

    def to_dict(self) -> dict:
        """JSON-able record: ``{"policy": spec, "gain": k, "profile": FreeFlowProfile.to_json() or None}``."""
        return {"policy": self.spec, "gain": float(self.gain),
                "profile": None if self.profile is None else self.profile.to_json()}

    def describe(self) -> dict:
        """A short JSON-able record for run logs: the spec, the gain and the profile's fit summary."""
        return {"policy": self.spec, "gain": float(self.gain),
                "profile": None if self.profile is None else dict(self.profile.fit, lookahead_s=self.profile.lookahead_s)}
