"""Pytrees of the simulator: parameters, state, per-step info, and the arrival-process interface.

Shapes use ``N`` = ``EnvParams.max_agents`` agent slots and ``W`` = waypoints per route. A batch of environments
(``jax.vmap`` over ``reset``/``step``) adds a leading axis ``B`` to every array of ``EnvState`` and ``StepInfo``.
``EnvParams`` has only static fields: it is hashable, so it can be a static argument of ``jax.jit``.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
from jaxtyping import Array, Bool, Float, Int

from resp_env.cbf import CBFParams
from resp_env.desired import DesiredPolicy
from resp_env.filter import GAMMA_MAX, FilterParams
from resp_env.gamma_sampler import GammaSampler
from resp_env.priority import PriorityLaw
from resp_env.types import Scene

ACTION_MODES = ("responsibility", "control")
GAMMA_RANGE = (FilterParams().gamma_floor, GAMMA_MAX)
"""The gamma the filter supports with its default settings, ``[-beta1 + gamma_margin, gamma_max] = [-0.09, 1e4]``:
the responsibility action space. ``step`` clips gamma actions into ``EnvParams.gamma_action_range``."""
OBSERVATION_FRAMES = ("world", "ego")
DEFAULT_SPEED_LIMIT = 30.0
"""m/s per velocity component; the observation's default speed bound (``ObservationLimits.speed``) is the same, so
velocity features never saturate."""


class RewardWeights(eqx.Module):
    """Weights of the per-agent reward (``resp_env.rewards``):

    ``r_i = progress * (v_i . t_i) dt - deviation * |u_safe_i - u_des_i|^2 dt - collision * collided_i
    + arrival * arrived_i``, with ``t_i`` the unit vector towards the agent's current route waypoint.
    ``shared``: every present agent gets the team's mean; ``priority_weighted`` (implies shared): progress against
    the desired speed (the time lost) and the team's sum weighted by the agents' priorities (``EnvState.priority``;
    formula in ``resp_env.rewards``).
    """

    progress: float = eqx.field(static=True, default=1.0)
    deviation: float = eqx.field(static=True, default=0.1)
    collision: float = eqx.field(static=True, default=10.0)
    arrival: float = eqx.field(static=True, default=1.0)
    shared: bool = eqx.field(static=True, default=False)
    priority_weighted: bool = eqx.field(static=True, default=False)


class ObservationLimits(eqx.Module):
    """Finite bounds of the observation (``resp_env.observation.observation_bounds``); features are clipped to
    them, so every observation lies in the declared space. Positions saturate at ``position`` m from the origin,
    velocities at ``speed`` m/s per component, radii at ``radius`` m (relative quantities at twice the bound)."""

    position: float = eqx.field(static=True, default=100.0)
    speed: float = eqx.field(static=True, default=DEFAULT_SPEED_LIMIT)
    radius: float = eqx.field(static=True, default=5.0)


class EnvState(eqx.Module):
    """State of one environment (all arrays; slots of departed agents are reused by later arrivals).

    - ``states (N, 4)``: ``[px, py, vx, vy]`` (m, m/s).
    - ``present (N,)``: slot holds an active agent.
    - ``agent_id (N,)``: id of the agent in each slot (-1 when empty); ids are never reused within an episode.
    - ``radii (N,)``: disc radius (m).
    - ``route (N, W, 2)``: waypoint polyline per agent; the last waypoint is its exit/goal.
    - ``target_index (N,)``: index into ``route`` of the waypoint the agent is heading to (>= 1).
    - ``desired_speed (N,)``: target speed of the ``linear_feedback`` desired policy (m/s).
    - ``u_des (N, 2)``: the agent's constant desired acceleration (used by ``constant_acceleration``).
    - ``gamma (N,)``: gamma drawn by the sampler (per episode, or refreshed every step).
    - ``priority (N,)``: the agent's priority (value of time), drawn when it enters (``resp_env.priority``; 1
      without a law).
    - ``time ()``: steps taken since reset.
    - ``time_limit ()``: the step count at which the episode is truncated; ``reset`` sets ``EnvParams.horizon``.
      A value, not a static field, so a host face can set another horizon (``max_cycles``) without a recompile
      (``wrappers.host.start_episode``).
    - ``next_id ()``: the id the next arriving agent receives.
    - ``key``: the PRNG key of the step (or reset) that produced this state, for replays.
    - ``unsafe_start (N,)``: the agent was present at ``reset`` in a pair that broke the admission rule
      (``resp_env.env.start_unsafe``); arrivals never are (they wait instead). Cleared when the agent leaves.
    - ``history (T, N, 6)``, ``history_mask (T, N)``: each agent's own last ``T = EnvParams.desired.history_steps``
      states as rows ``[type, x, y, vx, vy, psi]`` (the last row is the current state; psi along the velocity, or
      towards the target waypoint below ``resp_env.features.HEADING_MIN_SPEED``), for a desired policy that reads
      them (a learned one); ``T = 0`` otherwise. A slot's rows are cleared when a new agent enters it.
    """

    states: Float[Array, "N 4"]
    present: Bool[Array, "N"]
    agent_id: Int[Array, "N"]
    radii: Float[Array, "N"]
    route: Float[Array, "N W 2"]
    target_index: Int[Array, "N"]
    desired_speed: Float[Array, "N"]
    u_des: Float[Array, "N 2"]
    gamma: Float[Array, "N"]
    priority: Float[Array, "N"]
    time: Int[Array, ""]
    time_limit: Int[Array, ""]
    next_id: Int[Array, ""]
    key: jax.Array
    unsafe_start: Bool[Array, "N"]
    history: Float[Array, "T N 6"]
    history_mask: Bool[Array, "T N"]


class StepInfo(eqx.Module):
    """What ``step`` reports besides observations, rewards and done flags (per slot unless noted).

    A slot's outputs refer to the agent named by ``agent_id``: an agent that acted this step (``acted``; it may
    have terminated, in which case the returned state has freed its slot) or one that arrived this step
    (``spawned``; its reward is 0). Arrivals only take slots that were free before the step, so the two never mix.

    - ``u_des (N, 2)``: desired control fed to the filter (the action in ``control`` mode).
    - ``u_safe (N, 2)``: applied control (filter output, or the clipped desired control with the filter off).
    - ``gamma (N,)``: gamma used by the filter (the action in ``responsibility`` mode, else the sampled gamma).
    - ``slack ()``: the filter's slack eps (0 with the filter off).
    - ``filter_resolved ()``: the filter's first pass missed its tolerance and the scene was re-solved.
    - ``filter_fallback ()``: the solve still failed and the filter's safe fallback was applied
      (``resp_env.filter``); never an unconverged solve.
    - ``min_distance ()``: smallest clearance ``|p_i - p_j| - r_i - r_j`` over present pairs after the move
      (m; ``NO_PAIR_DISTANCE`` when fewer than two agents); negative means a collision.
    - ``collided (N,)``: the agent overlaps another after the move.
    - ``arrived (N,)``: the agent passed its exit this step.
    - ``acted (N,)``: slot held an agent at the start of the step.
    - ``spawned (N,)``: an agent arrived into this slot during the step.
    - ``agent_id (N,)``: agent each slot's outputs belong to (-1 when neither acted nor spawned).
    - ``filter_ok ()``: the filter's solve converged (``diagnostics.converged``; True with the filter off).
    - ``episode_done ()``: nothing more can happen: time limit reached, or no agent left and no arrival process.
    - ``arrivals_held ()``: candidate arrivals the admission rule held back this step (their new pairs broke the
      CBF's start conditions or could not stop within their clearance at ``u_max``, or they exceeded the speed
      limit; ``resp_env.env.start_unsafe``). The arrival process proposes them again on a later step.
    - ``filter_pruned_violation ()``: with pair pruning (``FilterParams.neighbours``) the filter's first solution
      violated a pruned pair's row and the step re-solved with it (``resp_env.pruning``; False unpruned).
    """

    u_des: Float[Array, "N 2"]
    u_safe: Float[Array, "N 2"]
    gamma: Float[Array, "N"]
    slack: Float[Array, ""]
    filter_resolved: Bool[Array, ""]
    filter_fallback: Bool[Array, ""]
    min_distance: Float[Array, ""]
    collided: Bool[Array, "N"]
    arrived: Bool[Array, "N"]
    acted: Bool[Array, "N"]
    spawned: Bool[Array, "N"]
    agent_id: Int[Array, "N"]
    filter_ok: Bool[Array, ""]
    episode_done: Bool[Array, ""]
    arrivals_held: Int[Array, ""]
    filter_pruned_violation: Bool[Array, ""]


class ArrivalProcess(eqx.Module):
    """Interface of a scenario's arrival process, called inside the jitted ``step``.

    ``__call__(key, state, params)`` returns a ``Scene`` of ``max_per_step`` candidate agents whose ``present``
    marks those that want to enter now (the process checks its own spawn clearance against ``state``). The env
    places them, in order, into slots that were free before the step; candidates beyond the free slots are
    dropped. ``agent_id`` of the candidates is ignored (the env assigns fresh ids).
    """

    max_per_step: int = eqx.field(static=True, default=0)

    @abc.abstractmethod
    def __call__(self, key: jax.Array, state: EnvState, params: "EnvParams") -> Scene:
        """Candidate arrivals of this step (see the class docstring)."""


def _default_filter() -> FilterParams:
    # A 0.2 m radius margin absorbs the zero-order-hold discretisation at dt = 0.1. Gains 2 (not 1): the HOCBF
    # needs bd + a1 b >= 0 at the start, which head-on corridor agents closing at ~4 m/s from ~5 m violate with
    # a1 = 1 (2 of 1,000 seeded episodes then collided); with a1 = a2 = 2 none did, in either scene.
    return FilterParams(cbf=CBFParams(a1=2.0, a2=2.0, margin=0.2))


class EnvParams(eqx.Module):
    """Static configuration of the simulator.

    - ``dt``: step (s); ``horizon``: steps until truncation (the ``EnvState.time_limit`` that ``reset`` sets);
      ``max_agents``: slots N.
    - ``filter``: the responsibility filter's settings; ``use_filter``: apply it (else clip to ``|u| <= u_max``).
    - ``action_mode``: ``"responsibility"`` (action = the agent's gamma, shape ``(N,)`` or ``(N, 1)``; the filter
      projects the desired policy's controls) or ``"control"`` (action = acceleration ``(N, 2)``, filtered with the
      sampled gamma).
    - ``desired``: the ``resp_env.desired.DesiredPolicy`` giving u_des (name, gain and, for ``free_flow``, the road
      profile the env looks each agent's target speed up in; a learned policy reads each agent's history, kept in
      ``EnvState.history``).
    - ``gamma``: the gamma sampler (fixed / uniform / corridor_bimodal / priority_road; per episode or per step).
    - ``gamma_action_range``: bounds of the responsibility action space (default ``GAMMA_RANGE``); ``step`` clips
      gamma actions into it, and ``control`` actions into ``|u_c| <= filter.u_max``.
    - ``rewards``: reward weights; ``n_neighbours``: neighbours in the observation.
    - ``priority``: the law of the agents' priorities (``resp_env.priority.PriorityLaw``; ``None``: all 1).
    - ``waypoint_lookahead``: distance (m, along the segment) before a route waypoint at which the agent turns to
      the next one; the exit itself must be passed.
    - ``terminate_on_collision``: collided agents terminate (and leave); else they stay and only get the penalty.
    - ``arrivals``: the scenario's arrival process (``None``: no arrivals after reset).
    - ``max_episode_agents``: at most this many agents per episode (initial ones included; later arrivals are
      held back once ``next_id`` reaches it); ``None``: no cap. Bounds the PettingZoo roster of dynamic episodes.
    - ``observation_frame``: ``"world"`` (vectors in the world frame) or ``"ego"`` (vectors rotated into each
      agent's frame, x along its heading to the current waypoint; ``resp_env.observation``).
    - ``observation_limits``: the finite observation bounds (``ObservationLimits``).
    - ``speed_limit`` (m/s): the physical speed limit, per velocity component: ``step`` intersects every agent's
      box with ``|v_c + u_c dt| <= speed_limit`` (``resp_env.env.control_bounds``), so the filter knows it and
      braking towards rest is always allowed; ``|v| <= sqrt(2) speed_limit``. ``None``: no limit.
    """

    dt: float = eqx.field(static=True, default=0.1)
    horizon: int = eqx.field(static=True, default=200)
    max_agents: int = eqx.field(static=True, default=6)
    filter: FilterParams = eqx.field(static=True, default_factory=_default_filter)
    use_filter: bool = eqx.field(static=True, default=True)
    action_mode: str = eqx.field(static=True, default="responsibility")
    desired: DesiredPolicy = eqx.field(static=True, default=DesiredPolicy())
    gamma: GammaSampler = eqx.field(static=True, default=GammaSampler())
    gamma_action_range: tuple[float, float] = eqx.field(static=True, default=GAMMA_RANGE)
    rewards: RewardWeights = eqx.field(static=True, default=RewardWeights())
    n_neighbours: int = eqx.field(static=True, default=4)
    waypoint_lookahead: float = eqx.field(static=True, default=2.0)
    terminate_on_collision: bool = eqx.field(static=True, default=True)
    arrivals: ArrivalProcess | None = eqx.field(static=True, default=None)
    max_episode_agents: int | None = eqx.field(static=True, default=None)
    observation_frame: str = eqx.field(static=True, default="world")
    observation_limits: ObservationLimits = eqx.field(static=True, default=ObservationLimits())
    speed_limit: float | None = eqx.field(static=True, default=DEFAULT_SPEED_LIMIT)
    priority: PriorityLaw | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action_mode {self.action_mode!r}; choose one of {', '.join(ACTION_MODES)}")
        if self.max_agents < 1:
            raise ValueError(f"max_agents must be >= 1, got {self.max_agents}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.dt <= 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        lo, hi = self.gamma_action_range
        floor, ceiling = self.filter.gamma_range
        if not floor <= lo <= hi <= ceiling:
            raise ValueError(f"gamma_action_range {self.gamma_action_range} must lie within the filter's gamma range "
                             f"[{floor}, {ceiling}]")
        if self.observation_frame not in OBSERVATION_FRAMES:
            raise ValueError(
                f"unknown observation_frame {self.observation_frame!r}; choose one of {', '.join(OBSERVATION_FRAMES)}"
            )
        if self.speed_limit is not None and not self.speed_limit > 0:
            raise ValueError(f"speed_limit must be > 0 (m/s) or None, got {self.speed_limit}")
        if self.max_episode_agents is not None and self.max_episode_agents < 1:
            raise ValueError(f"max_episode_agents must be >= 1 or None, got {self.max_episode_agents}")
