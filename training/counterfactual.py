"""Counterfactual responsibility: replay a recorded scene with some agents' gamma altered, and compare.

Scenes (``load_replay_scene``):

- ``CACHE:INDEX``: scene ``INDEX`` of a real-data cache (``resp data interaction``), simulated in the scene's ego
  frame. Each agent's route is its recorded future path from T (``route_waypoints`` points subsampled from the
  observed future positions), extended ``ROUTE_EXTENSION`` m along its final direction (its yaw at T if it does
  not move) so that no agent leaves during the replay. Its desired speed is its mean recorded speed over the
  observed future; ``desired_gain`` is the cache's. The recorded history before T seeds the learned policies'
  history, and the recorded control at T is what the ``posterior`` mode conditions on. Agents are named by their
  recorded ``track_id``.
- ``FILE.npz``: a saved scene (``save_scene_file``), the format below. Agents are named by ``str(agent_id)``.

Scene file format (``SCENE_FORMAT`` ``"resp.scene"``, version 1; a NumPy ``.npz`` without pickles; ``N`` slots,
``W`` route waypoints, ``T`` history steps):

- ``format`` (0-d str), ``format_version`` (0-d int), ``dt`` (0-d float, s), ``desired_gain`` (0-d float);
- the ``resp_env.types.Scene`` fields: ``states (N, 4)``, ``present (N,)``, ``radii (N,)``, ``route (N, W, 2)``,
  ``desired_speed (N,)``, ``u_des (N, 2)``, ``agent_id (N,)`` (ints, -1 for empty slots);
- optional history before the scene's state (for learned policies): ``history_states (T, N, 4)``,
  ``history_heading (T, N)``, ``history_mask (T, N)``, ``agent_type (N,)``;
- optional ``control (N, 2)``: the observed control at the scene's state (world frame), for ``posterior``.

Factual and counterfactual: both start from ``reset`` of the same scene with the same key and run the same
policy (a checkpoint: gamma drawn from its prior every step for all agents jointly, from the scene seen by its
first slot, the recorded ego, as the model was trained; or ``fixed:VALUE``). The *factual* replay is the
simulator's replay with the policy's own gamma for everyone, not the recording; the *counterfactual* replaces the
gamma of the chosen agents: ``selfish`` (a high gamma, default ``SELFISH_GAMMA``: deviating is costly, others must
make way), ``yielding`` (the convexity floor ``-beta1 + gamma_margin``: it takes the whole burden) or
``posterior`` (a draw from the learned posterior q(z | s, u) given the recorded controls at T, held for the
replay). ``--gamma`` sets the value for ``selfish``/``yielding``. Both worlds run in one vmapped, jitted call, so
an unaltered counterfactual reproduces the factual replay exactly. Agents stay after a collision
(``terminate_on_collision=False``) so that every agent is compared over the whole replay.

Per agent: ``min_distance`` (smallest clearance to any other agent, m), ``collision``, ``distance_travelled``
(m), ``delay_s`` (distance behind the factual replay at the end, divided by the factual mean speed: the time it
would need to catch up), ``control_effort`` (``sum |u|^2 dt``), ``deviation`` (``sum |u - u_des|^2 dt``) and the
mean gamma.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from agents.policies import History, ResponsibilityCVAEPolicy, GammaOverride, policy_filter_params
from resp_env.atomic import atomic_path
from resp_env.env import reset
from resp_env.env_types import EnvParams
from resp_env.filter import FilterParams
from resp_env.cbf import CBFParams
from resp_env.gamma_sampler import GammaSampler
from resp_env.rollout import Trajectory, episode
from resp_env.types import Scene
from training.run_folder import atomic_write_bytes, save_figure, write_json

SCENE_FORMAT = "resp.scene"
SCENE_FORMAT_VERSION = 1
MODES = ("selfish", "yielding", "posterior")
SELFISH_GAMMA = 10.0
ROUTE_WAYPOINTS = 8
ROUTE_EXTENSION = 50.0
MIN_MOVE = 0.5  # m: a recorded path shorter than this gives no direction
OTHER_COLOURS = ("C0", "C1", "C2", "C4", "C5", "C6", "C7", "C8", "C9")  # no red: red marks altered agents
SCENE_FIELDS = ("states", "present", "radii", "route", "desired_speed", "u_des", "agent_id")


@dataclasses.dataclass
class ReplayScene:
    """A scene to replay: ``scene`` (NumPy ``Scene`` of N slots), optional ``history`` before it, optional observed
    ``control (N, 2)``, ``labels`` (agent name per slot, ``""`` for empty slots), ``dt``, ``desired_gain``, and the
    recorded future ``future (H, N, 2)``/``future_mask (H, N)`` when there is one (drawn in plots)."""

    scene: Scene
    labels: list[str]
    dt: float
    desired_gain: float
    source: str
    history: History | None = None
    control: np.ndarray | None = None
    future: np.ndarray | None = None
    future_mask: np.ndarray | None = None

    @property
    def n_slots(self) -> int:
        return int(np.asarray(self.scene.present).shape[0])


# -- scene files -----------------------------------------------------------------------------------------------
def save_scene_file(path: str | Path, replay: ReplayScene) -> Path:
    """Write ``replay`` in the scene file format (module docstring), atomically."""
    import io

    arrays = {name: np.asarray(getattr(replay.scene, name)) for name in SCENE_FIELDS}
    arrays.update(format=np.asarray(SCENE_FORMAT), format_version=np.asarray(SCENE_FORMAT_VERSION),
                  dt=np.asarray(replay.dt), desired_gain=np.asarray(replay.desired_gain))
    if replay.history is not None:
        arrays.update(history_states=np.asarray(replay.history.states), history_heading=np.asarray(replay.history.heading),
                      history_mask=np.asarray(replay.history.mask), agent_type=np.asarray(replay.history.agent_type))
    if replay.control is not None:
        arrays["control"] = np.asarray(replay.control)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return atomic_write_bytes(path, buffer.getvalue())


def load_scene_file(path: str | Path) -> ReplayScene:
    """Read a scene file; malformed files raise ``ValueError`` naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such scene file")
    try:
        data = dict(np.load(path, allow_pickle=False))
    except (ValueError, OSError) as err:
        raise ValueError(f"{path}: not a resp scene file ({err})") from None
    if str(data.get("format", "")) != SCENE_FORMAT:
        raise ValueError(f"{path}: not a resp scene file (format {str(data.get('format'))!r}, expected {SCENE_FORMAT!r})")
    if int(data["format_version"]) != SCENE_FORMAT_VERSION:
        raise ValueError(f"{path}: scene format version {int(data['format_version'])}, expected {SCENE_FORMAT_VERSION}")
    missing = [name for name in SCENE_FIELDS + ("dt", "desired_gain") if name not in data]
    if missing:
        raise ValueError(f"{path}: missing scene field(s) {', '.join(missing)}")
    n = data["states"].shape[0]
    expected = {"states": (n, 4), "present": (n,), "radii": (n,), "desired_speed": (n,), "u_des": (n, 2), "agent_id": (n,)}
    for name, shape in expected.items():
        if data[name].shape != shape:
            raise ValueError(f"{path}: {name} has shape {data[name].shape}, expected {shape}")
    if data["route"].ndim != 3 or data["route"].shape[0] != n or data["route"].shape[2] != 2:
        raise ValueError(f"{path}: route has shape {data['route'].shape}, expected ({n}, W, 2)")
    for name in ("states", "radii", "route", "desired_speed", "u_des"):
        bad = ~np.isfinite(data[name]) & np.asarray(data["present"], bool).reshape((n,) + (1,) * (data[name].ndim - 1))
        if bad.any():
            raise ValueError(f"{path}: {name} has non-finite values for present agents")
    scene = Scene(
        states=data["states"].astype(np.float32), present=data["present"].astype(bool),
        radii=data["radii"].astype(np.float32), route=data["route"].astype(np.float32),
        desired_speed=data["desired_speed"].astype(np.float32), u_des=data["u_des"].astype(np.float32),
        agent_id=np.where(data["present"], data["agent_id"], -1).astype(np.int32),
    )
    history = None
    if "history_states" in data:
        history = History(
            states=data["history_states"].astype(np.float32), heading=data["history_heading"].astype(np.float32),
            mask=data["history_mask"].astype(bool), agent_type=data["agent_type"].astype(np.int32),
            agent_id=scene.agent_id,
        )
    labels = [str(int(i)) if p else "" for i, p in zip(scene.agent_id, scene.present)]
    return ReplayScene(scene=scene, labels=labels, dt=float(data["dt"]), desired_gain=float(data["desired_gain"]),
                       source=str(path), history=history,
                       control=data["control"].astype(np.float32) if "control" in data else None)


# -- recorded scenes -------------------------------------------------------------------------------------------
def _route_from_future(position: np.ndarray, future: np.ndarray, yaw: float, n_waypoints: int) -> np.ndarray:
    """``(W, 2)`` waypoints: the current position, the observed future path subsampled, then an extension."""
    path = np.concatenate([position[None], future])
    picks = np.linspace(0, len(path) - 1, n_waypoints - 1).round().astype(int)
    waypoints = path[picks]
    tail = path[-1] - path[max(len(path) - 4, 0)]
    if np.linalg.norm(tail) < MIN_MOVE:
        tail = path[-1] - path[0]
    direction = tail / np.linalg.norm(tail) if np.linalg.norm(tail) >= MIN_MOVE else np.array([np.cos(yaw), np.sin(yaw)])
    return np.concatenate([waypoints, (path[-1] + ROUTE_EXTENSION * direction)[None]]).astype(np.float32)


def replay_from_sample(sample, labels: list[str], dt: float, desired_gain: float, source: str,
                       n_waypoints: int = ROUTE_WAYPOINTS) -> ReplayScene:
    """A ``ReplayScene`` from one (unbatched, NumPy) ``SceneSample``, in its ego frame (module docstring)."""
    present = np.asarray(sample.present, bool)
    states = np.asarray(sample.states, np.float32)
    n = present.shape[0]
    yaw = np.asarray(sample.history)[-1, :, 5]
    route = np.zeros((n, n_waypoints, 2), np.float32)
    speed = np.zeros(n, np.float32)
    future, future_mask = np.asarray(sample.future), np.asarray(sample.future_mask, bool)
    for i in np.flatnonzero(present):
        # The observed prefix of the future (the track may end, or have a gap, inside the horizon).
        mask_i = future_mask[:, i]
        n_observed = len(mask_i) if mask_i.all() else int(np.argmin(mask_i))
        prefix = future[:n_observed, i]
        route[i] = _route_from_future(states[i, :2], prefix, float(yaw[i]), n_waypoints)
        if len(prefix):
            travelled = np.linalg.norm(np.diff(np.concatenate([states[i, None, :2], prefix]), axis=0), axis=-1).sum()
            speed[i] = travelled / (len(prefix) * dt)
        else:
            speed[i] = np.linalg.norm(states[i, 2:])
    history = np.asarray(sample.history)
    recorded = History(
        states=history[:-1, :, 1:5].astype(np.float32), heading=history[:-1, :, 5].astype(np.float32),
        mask=np.asarray(sample.history_mask, bool)[:-1], agent_type=history[-1, :, 0].astype(np.int32),
        agent_id=np.where(present, np.arange(n), -1).astype(np.int32),
    )
    scene = Scene(states=states, present=present, radii=np.asarray(sample.radii, np.float32), route=route,
                  desired_speed=speed, u_des=np.zeros((n, 2), np.float32),
                  agent_id=np.where(present, np.arange(n), -1).astype(np.int32))
    return ReplayScene(scene=scene, labels=labels, dt=dt, desired_gain=desired_gain, source=source, history=recorded,
                       control=np.asarray(sample.u, np.float32), future=future, future_mask=future_mask)


def load_cache_scene(path: str | Path, index: int) -> ReplayScene:
    """Scene ``index`` of a real-data cache as a ``ReplayScene`` (labels: the recorded track ids)."""
    from training.data.cache import load_scene_set

    scene_set = load_scene_set(path)
    if not 0 <= index < scene_set.n_scenes:
        raise ValueError(f"{path}: scene index {index} out of range (the cache has {scene_set.n_scenes} scenes)")
    sample = jax.tree_util.tree_map(lambda x: x[0], scene_set.samples(indices=np.array([index])))
    rows = scene_set.scene_rows[index]
    table = scene_set.table
    labels = [str(table.track_id[table.track[r]]) if r >= 0 else "" for r in rows]
    return replay_from_sample(sample, labels, float(scene_set.metadata.get("dt", 0.1)),
                              float(scene_set.config.desired_gain), f"{path}:{index}")


def load_replay_scene(spec: str) -> ReplayScene:
    """``CACHE:INDEX`` (a real-data cache and a scene index) or a scene file path."""
    head, sep, tail = spec.rpartition(":")
    if sep and tail.isdigit() and Path(head).is_file():
        return load_cache_scene(head, int(tail))
    if not Path(spec).is_file():
        raise FileNotFoundError(f"{spec}: no such scene file (or CACHE:INDEX with an existing cache)")
    return load_scene_file(spec)


# -- running -----------------------------------------------------------------------------------------------------
def replay_params(replay: ReplayScene, policy, n_steps: int) -> EnvParams:
    """Env settings of a replay: the scene's dt and gain, no arrivals, agents stay after collisions, the
    policy's filter weights (``policy_filter_params``)."""
    default = FilterParams(cbf=CBFParams(margin=0.2))
    return EnvParams(
        dt=replay.dt, horizon=n_steps, max_agents=replay.n_slots, filter=policy_filter_params(policy, default),
        action_mode="responsibility", desired_policy="linear_feedback", desired_gain=replay.desired_gain,
        gamma=GammaSampler(kind="fixed", value=1.0), terminate_on_collision=False, arrivals=None,
    )


@eqx.filter_jit
def _run_worlds(key, scene, recorded, policy, masks, values, params, n_steps):
    """Episodes of ``GammaOverride(policy, masks[w], values[w])`` for each world w, same key: ``(W, T, ...)``."""
    def world(mask, value):
        return episode(key, params, scene, GammaOverride(policy, mask, value), n_steps, recorded)[1]

    return jax.vmap(world)(masks, values)


def _to_jax(tree):
    return jax.tree_util.tree_map(jnp.asarray, tree)


def counterfactual_gamma(replay: ReplayScene, policy, params: EnvParams, mode: str, gamma: float | None,
                         key: jax.Array) -> np.ndarray:
    """The gamma ``(N,)`` the altered agents get in ``mode`` (every slot's value; the mask picks the agents)."""
    n = replay.n_slots
    if mode == "selfish":
        return np.full(n, SELFISH_GAMMA if gamma is None else gamma, np.float32)
    if mode == "yielding":
        value = params.filter.gamma_floor if gamma is None else gamma
        if value < params.filter.gamma_floor:
            raise ValueError(f"gamma {value} is below the convexity floor {params.filter.gamma_floor}")
        return np.full(n, value, np.float32)
    if mode != "posterior":
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    if not isinstance(policy, ResponsibilityCVAEPolicy):
        raise ValueError("--mode posterior needs a learned responsibility checkpoint as --policy")
    if replay.control is None:
        raise ValueError(f"{replay.source}: the scene has no observed control, which --mode posterior needs")
    if gamma is not None:
        raise ValueError("--gamma has no meaning with --mode posterior (gamma comes from the posterior)")
    state, _ = reset(key, params, _to_jax(replay.scene))
    carry = policy.init(state, params, None if replay.history is None else _to_jax(replay.history))
    return np.asarray(policy.posterior_gamma(jax.random.fold_in(key, 7), state, carry, params,
                                             jnp.asarray(replay.control)))


def run_counterfactual(replay: ReplayScene, policy, altered: np.ndarray, values: np.ndarray, n_steps: int,
                       key: jax.Array, params: EnvParams | None = None) -> tuple[Trajectory, Trajectory]:
    """Factual and counterfactual replays ``(T, N, ...)`` each: ``altered (N,)`` slots get ``values (N,)``."""
    params = replay_params(replay, policy, n_steps) if params is None else params
    n = replay.n_slots
    masks = jnp.asarray(np.stack([np.zeros(n, bool), np.asarray(altered, bool)]))
    gammas = jnp.asarray(np.stack([np.zeros(n, np.float32), np.asarray(values, np.float32)]))
    recorded = None if replay.history is None else _to_jax(replay.history)
    worlds = _run_worlds(key, _to_jax(replay.scene), recorded, policy, masks, gammas, params, n_steps)
    worlds = jax.tree_util.tree_map(np.asarray, worlds)
    factual = jax.tree_util.tree_map(lambda x: x[0], worlds)
    counterfactual = jax.tree_util.tree_map(lambda x: x[1], worlds)
    return factual, counterfactual


# -- comparison --------------------------------------------------------------------------------------------------
def agent_outcomes(traj: Trajectory, dt: float) -> dict[str, np.ndarray]:
    """Per-slot outcomes ``(N,)`` of one replay with a fixed roster (module docstring)."""
    acted = np.asarray(traj.acted)
    pos = np.asarray(traj.final_states)[..., :2]  # (T, N, 2) after each step
    radii = np.asarray(traj.radii)[0]
    gap = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1) - radii[None, :, None] - radii[None, None, :]
    both = acted[:, :, None] & acted[:, None, :] & ~np.eye(acted.shape[1], dtype=bool)[None]
    gap = np.where(both, gap, np.inf)
    min_distance = gap.min(axis=(0, 2))
    start = np.asarray(traj.states)[0, :, :2]
    path = np.concatenate([start[None], pos], axis=0)
    travelled = (np.linalg.norm(np.diff(path, axis=0), axis=-1) * acted).sum(0)
    u, u_des = np.asarray(traj.u_safe), np.asarray(traj.u_des)
    effort = ((u**2).sum(-1) * acted).sum(0) * dt
    deviation = (((u - u_des) ** 2).sum(-1) * acted).sum(0) * dt
    gamma = np.where(acted, np.asarray(traj.gamma), np.nan)
    return {
        "min_distance": min_distance, "collision": (gap < 0).any(axis=(0, 2)), "distance_travelled": travelled,
        "control_effort": effort, "deviation": deviation,
        "gamma_mean": np.nanmean(np.where(acted.any(0), gamma, 0.0), axis=0),
    }


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def compare(replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory, altered: np.ndarray) -> dict:
    """JSON-able comparison: per agent (by label) and for the scene."""
    dt = replay.dt
    f, c = agent_outcomes(factual, dt), agent_outcomes(counterfactual, dt)
    duration = factual.u_safe.shape[0] * dt
    agents = {}
    present = np.asarray(replay.scene.present, bool)
    for i in np.flatnonzero(present):
        mean_speed = f["distance_travelled"][i] / duration
        delay = (f["distance_travelled"][i] - c["distance_travelled"][i]) / max(mean_speed, 0.1)

        def outcome(o):
            return {"min_distance": _finite(o["min_distance"][i]), "collision": bool(o["collision"][i]),
                    "distance_travelled": float(o["distance_travelled"][i]), "control_effort": float(o["control_effort"][i]),
                    "deviation": float(o["deviation"][i]), "gamma_mean": float(o["gamma_mean"][i])}

        agents[replay.labels[i]] = {"slot": int(i), "altered": bool(altered[i]), "factual": outcome(f),
                                    "counterfactual": outcome(c), "delay_s": float(delay)}

    def scene_outcome(traj, o):
        return {"min_distance": _finite(np.min(o["min_distance"][present], initial=np.inf)),
                "collision": bool(o["collision"][present].any()),
                "slack_max": float(np.max(traj.slack)), "slack_sum": float(np.sum(traj.slack))}

    return {"agents": agents, "scene": {"factual": scene_outcome(factual, f), "counterfactual": scene_outcome(counterfactual, c)}}


# -- figures -----------------------------------------------------------------------------------------------------
def _extent(replay: ReplayScene, *trajs: Trajectory, pad: float = 3.0) -> tuple[float, float, float, float]:
    present = np.asarray(replay.scene.present, bool)
    pts = np.concatenate([np.asarray(t.final_states)[:, present, :2].reshape(-1, 2) for t in trajs]
                         + [np.asarray(replay.scene.states)[present, :2]])
    centre = 0.5 * (pts.min(0) + pts.max(0))
    half = 0.5 * float(np.max(pts.max(0) - pts.min(0))) + pad
    return (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)


def plot_side_by_side(path: Path, replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory,
                      altered: np.ndarray, title: str) -> None:
    """Paths of every agent in both replays (altered agents in red), recorded future dashed where known."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    present = np.asarray(replay.scene.present, bool)
    extent = _extent(replay, factual, counterfactual)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5), sharex=True, sharey=True)
    for ax, traj, name in zip(axes, (factual, counterfactual), ("factual", "counterfactual")):
        path_xy = np.concatenate([np.asarray(traj.states)[:1, :, :2], np.asarray(traj.final_states)[..., :2]])
        for i in np.flatnonzero(present):
            colour = "crimson" if altered[i] else OTHER_COLOURS[i % len(OTHER_COLOURS)]
            ax.plot(path_xy[:, i, 0], path_xy[:, i, 1], color=colour, lw=2.5 if altered[i] else 1.5)
            ax.add_patch(plt.Circle(tuple(path_xy[-1, i]), float(replay.scene.radii[i]), color=colour, alpha=0.35))
            ax.plot(*path_xy[0, i], "o", color=colour, ms=4)
            ax.annotate(replay.labels[i], tuple(path_xy[0, i]), fontsize=8)
            if replay.future is not None:
                keep = replay.future_mask[: path_xy.shape[0] - 1, i]
                ax.plot(replay.future[: len(keep), i, 0][keep], replay.future[: len(keep), i, 1][keep], ls="--",
                        color="0.5", lw=0.8)
        gamma_txt = ", ".join(f"{replay.labels[i]}:{np.nanmean(np.asarray(traj.gamma)[:, i]):.2f}" for i in np.flatnonzero(present))
        ax.set_title(f"{name}\nmean gamma {gamma_txt}", fontsize=9)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def animate_side_by_side(path: Path, replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory,
                         size_px: int = 320, max_frames: int = 60) -> None:
    """A GIF: factual (left) and counterfactual (right) frame by frame, discs coloured by gamma."""
    import imageio.v2 as imageio

    from resp_env.render import SceneRenderer

    extent = _extent(replay, factual, counterfactual)
    gamma_hi = float(max(1.0, np.nanmax(np.asarray(factual.gamma)), np.nanmax(np.asarray(counterfactual.gamma))))
    renderers = [SceneRenderer(extent, size_px, gamma_range=(0.0, gamma_hi)) for _ in range(2)]
    n_steps = factual.u_safe.shape[0]
    stride = max(1, int(np.ceil(n_steps / max_frames)))
    frames = []
    for t in range(0, n_steps, stride):
        images = []
        for renderer, traj, name in zip(renderers, (factual, counterfactual), ("factual", "counterfactual")):
            renderer.draw(np.asarray(traj.final_states)[t], np.asarray(traj.acted)[t], np.asarray(traj.radii)[t],
                          np.asarray(traj.gamma)[t], np.asarray(traj.route)[t], title=f"{name}  t={(t + 1) * replay.dt:.1f}s")
            images.append(renderer.rgb())
        frames.append(np.concatenate(images, axis=1))
    with atomic_path(path, suffix=".gif") as tmp:
        imageio.mimsave(tmp, frames, duration=replay.dt * stride * 1000, loop=0)


# -- the command -------------------------------------------------------------------------------------------------
def altered_mask(replay: ReplayScene, agents: list[str]) -> np.ndarray:
    """Slots of the named agents; unknown names raise ``ValueError`` listing the scene's agents."""
    known = [label for label in replay.labels if label]
    mask = np.zeros(replay.n_slots, bool)
    for name in agents:
        if name not in known:
            raise ValueError(f"agent {name!r} is not in scene {replay.source}; its agents are {', '.join(known)}")
        mask[replay.labels.index(name)] = True
    return mask


def counterfactual_command(scene: str, agents: list[str], gamma: float | None, mode: str, policy_spec: str,
                           n_steps: int, seed: int, out: str | Path, n_slots: int = 6, time_warm: bool = False) -> dict:
    """Everything ``resp counterfactual`` does; returns the summary written to ``OUT/summary.json``."""
    from agents.policies import load_policy

    if n_steps < 1:
        raise ValueError(f"--steps must be >= 1, got {n_steps}")
    replay = load_replay_scene(scene)
    policy = load_policy(policy_spec, n_slots, joint=True)
    if policy.action_mode != "responsibility":
        raise ValueError(f"--policy {policy_spec} chooses controls, not gamma: a counterfactual needs a responsibility "
                         "policy (a responsibility checkpoint or fixed:VALUE)")
    altered = altered_mask(replay, agents)
    params = replay_params(replay, policy, n_steps)
    key = jax.random.PRNGKey(seed)
    values = counterfactual_gamma(replay, policy, params, mode, gamma, key)
    start = time.perf_counter()
    factual, cf = run_counterfactual(replay, policy, altered, values, n_steps, key, params)
    timing = {"first_call_s": time.perf_counter() - start}
    if time_warm:
        start = time.perf_counter()
        run_counterfactual(replay, policy, altered, values, n_steps, key, params)
        timing["warm_call_s"] = time.perf_counter() - start
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "config": {"scene": scene, "agents": agents, "mode": mode, "gamma": gamma, "policy": policy_spec,
                   "steps": n_steps, "seed": seed, "n_slots": n_slots, "dt": replay.dt,
                   "counterfactual_gamma": {replay.labels[i]: float(values[i]) for i in np.flatnonzero(altered)},
                   "factual": "the simulator's replay of the scene with the policy's own gamma for every agent"},
        **compare(replay, factual, cf, altered),
        "timing": timing,
    }
    names = ", ".join(agents)
    plot_side_by_side(out / "comparison.png", replay, factual, cf, altered,
                      f"{replay.source}: {names} {mode} (gamma {', '.join(f'{values[i]:.2f}' for i in np.flatnonzero(altered))})")
    animate_side_by_side(out / "counterfactual.gif", replay, factual, cf)
    write_json(out / "summary.json", summary)
    return summary
