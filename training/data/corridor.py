"""Synthetic corridor dataset with ground-truth responsibilities (the paper's synthetic experiment).

Each example: a two-agent corridor scene from ``scenarios.corridor.corridor_scene`` (desired control = constant
acceleration), a responsibility allocation drawn from the ground-truth law
``resp_env.gamma_laws.corridor_bimodal`` (50% around ``[0.5 + skew, 0.5 - skew]``, 50% the opposite, skew growing
with the agents' x-distance; ``gamma_2 = 1 - gamma_1``), and the observed control ``u`` from Problem 2
(``resp_env.filter.batched_filter``). Saved as one ``.npz`` with the arrays and a JSON header (format version,
config, seed), written atomically.

Arrays of a dataset of ``n`` scenes (world frame): ``states (n, N, 4)``, ``present (n, N)``, ``radii (n, N)``,
``u_des (n, N, 2)``, ``u (n, N, 2)``, ``gamma (n, N)``, ``mode (n,)`` (0: agent 1 is the less responsible one),
``desired_speed (n, N)``, ``slack (n,)``, ``converged (n,)``, ``active (n,)`` (the pair constraint binds).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from training.progress import progress_bar

from resp_env.atomic import atomic_open
from resp_env.desired import DesiredContext
from resp_env.dynamics import DEFAULT_DT, step as dynamics_step
from resp_env.file_format import FileFormatError, check_header, json_entry, read_npz, require_keys
from resp_env.filter import FilterParams, batched_filter, default_bounds
from resp_env.gamma_laws import CorridorBimodalLaw, sample_corridor_bimodal
from resp_env.sample import AGENT_TYPE_VEHICLE, SceneSample
from scenarios.corridor import CorridorConfig, corridor_scene

FORMAT_NAME = "resp-corridor"
FORMAT_VERSION = 2  # 2: the header records the whole filter spec (1: four flat filter fields; still read)
ARRAY_FIELDS = ("states", "present", "radii", "u_des", "u", "gamma", "mode", "desired_speed", "slack", "converged", "active")
FUTURE_DT = DEFAULT_DT  # the one-step future stored in SceneSample.future (s)


# The filter fields a dataset of format version 1 recorded (flat, beside corridor and law); the rest of its filter
# spec was FilterParams' defaults.
_V1_FILTER_FIELDS = ("beta1", "beta2", "u_max", "solver")


@dataclasses.dataclass(frozen=True)
class CorridorDataConfig:
    """Everything that defines a corridor dataset besides ``n`` and ``seed`` (recorded in the file).

    ``corridor``: keyword arguments of ``CorridorConfig``; ``law``: of ``CorridorBimodalLaw``; ``filter``: the
    whole filter spec that solved Problem 2 (``FilterParams``, CBF included; the paper's objective, beta1 > 0).
    ``chunk``: scenes solved per batched-filter call.
    """

    corridor: dict = dataclasses.field(default_factory=dict)
    law: dict = dataclasses.field(default_factory=dict)
    filter: FilterParams = FilterParams()
    chunk: int = 2048

    def __post_init__(self) -> None:
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        if not isinstance(self.filter, FilterParams):
            raise ValueError(f"filter must be a FilterParams, got {type(self.filter).__name__}")
        if self.filter.objective != "paper":
            raise ValueError(f"the corridor data use the paper's objective (beta1 > 0), got {self.filter.objective!r}")
        for name, cls in (("corridor", CorridorConfig), ("law", CorridorBimodalLaw)):
            known = {f.name for f in dataclasses.fields(cls)}
            unknown = set(getattr(self, name)) - known
            if unknown:
                raise ValueError(f"unknown {name} option(s) {sorted(unknown)}; known: {sorted(known)}")
        if self.corridor_config().n_agents != 2:
            raise ValueError("the synthetic corridor law is defined for exactly 2 agents")

    def corridor_config(self) -> CorridorConfig:
        return CorridorConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.corridor.items()})

    def law_config(self) -> CorridorBimodalLaw:
        return CorridorBimodalLaw(**self.law)

    def filter_params(self) -> FilterParams:
        return self.filter

    def to_json(self) -> dict:
        """JSON-able, the filter as ``FilterParams.to_dict`` (the file header's ``config``)."""
        return {"corridor": dict(self.corridor), "law": dict(self.law), "filter": self.filter.to_dict(),
                "chunk": self.chunk}

    @classmethod
    def from_json(cls, values: dict) -> "CorridorDataConfig":
        """Inverse of ``to_json``; a version-1 header's config (flat ``beta1``, ``beta2``, ``u_max``, ``solver``)
        gets the filter spec it was made with (those fields, FilterParams' defaults otherwise)."""
        values = dict(values)
        flat = {name: values.pop(name) for name in _V1_FILTER_FIELDS if name in values}
        if flat:
            values["filter"] = FilterParams.from_dict(flat)
        elif isinstance(values.get("filter"), dict):
            values["filter"] = FilterParams.from_dict(values["filter"])
        return cls(**values)


@dataclasses.dataclass(frozen=True)
class CorridorDataset:
    """A generated (or loaded) corridor dataset: host numpy arrays (see module docstring) plus its provenance."""

    arrays: dict[str, np.ndarray]
    config: CorridorDataConfig
    seed: int

    def __len__(self) -> int:
        return int(self.arrays["states"].shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def subset(self, index: np.ndarray) -> "CorridorDataset":
        return CorridorDataset({k: v[index] for k, v in self.arrays.items()}, self.config, self.seed)


def _generate_chunk(keys: jax.Array, corridor: CorridorConfig, law: CorridorBimodalLaw, params: FilterParams) -> dict:
    def one_scene(key):
        k_scene, k_gamma = jax.random.split(key)
        scene = corridor_scene(k_scene, corridor)
        gamma, mode = sample_corridor_bimodal(k_gamma, scene.states, law)
        return scene, gamma, mode

    scenes, gamma, mode = jax.vmap(one_scene)(keys)
    n_agents = scenes.states.shape[1]
    lower, upper = default_bounds(n_agents, params, scenes.states.dtype)
    batch = (keys.shape[0],) + lower.shape
    result = batched_filter(
        scenes.u_des, scenes.states, gamma, scenes.present, scenes.radii, params,
        jnp.broadcast_to(lower, batch), jnp.broadcast_to(upper, batch),
    )
    return {
        "states": scenes.states,
        "present": scenes.present,
        "radii": scenes.radii,
        "u_des": scenes.u_des,
        "u": result.u,
        "gamma": gamma,
        "mode": mode,
        "desired_speed": scenes.desired_speed,
        "slack": result.slack,
        "converged": result.diagnostics.converged,
        "active": jnp.any(result.diagnostics.active_pairs, axis=-1),
    }


@functools.lru_cache(maxsize=8)
def _compiled_chunk(corridor: CorridorConfig, law: CorridorBimodalLaw, params: FilterParams):
    """One jitted chunk generator per configuration, shared by every call (compiling dominates small datasets)."""
    return jax.jit(lambda keys: _generate_chunk(keys, corridor, law, params))


def generate_corridor(
    n: int, seed: int, config: CorridorDataConfig = CorridorDataConfig(), progress: bool = True
) -> CorridorDataset:
    """Sample ``n`` corridor scenes with ground-truth gamma and their Problem-2 controls (deterministic in ``seed``).

    Scene ``k`` uses key ``fold_in(PRNGKey(seed), k)``, so a dataset's first scenes do not depend on ``n``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    corridor, law, params = config.corridor_config(), config.law_config(), config.filter_params()
    chunk_fn = _compiled_chunk(corridor, law, params)
    root = jax.random.PRNGKey(seed)
    chunk = config.chunk
    parts: list[dict] = []
    with progress_bar(total=n, desc="corridor scenes", unit="scene", disable=not progress) as bar:
        for start in range(0, n, chunk):
            count = min(chunk, n - start)
            # Every chunk has the compiled size (the last one is padded with extra scenes, then trimmed).
            index = jnp.arange(start, start + chunk)
            keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(index)
            out = jax.device_get(chunk_fn(keys))
            parts.append({k: np.asarray(v)[:count] for k, v in out.items()})
            bar.update(count)
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in ARRAY_FIELDS}
    return CorridorDataset(arrays, config, seed)


def _header(dataset: CorridorDataset) -> dict:
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "n": len(dataset),
        "seed": dataset.seed,
        "config": dataset.config.to_json(),
        "law": "corridor_bimodal (resp_env.gamma_laws)",
    }


def save_corridor(path: str | os.PathLike, dataset: CorridorDataset) -> Path:
    """Write ``dataset`` to ``path`` (``.npz``) atomically: a temporary file in the same folder, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = np.frombuffer(json.dumps(_header(dataset)).encode(), dtype=np.uint8)
    with atomic_open(path, "wb") as handle:
        np.savez(handle, header=header, **dataset.arrays)
    return path


def load_corridor(path: str | os.PathLike) -> CorridorDataset:
    """Read a file written by ``save_corridor``; clear errors for missing, unreadable or wrong-version files."""
    what = "resp corridor dataset"
    contents = read_npz(path, what)
    require_keys(path, contents, ("header",), what)
    header = json_entry(path, contents.pop("header"), what)
    if isinstance(header, dict) and header.get("format") == FORMAT_NAME and header.get("format_version") == 1:
        header = header | {"format_version": FORMAT_VERSION}  # version 1 differs only in its config (from_json)
    header = check_header(path, header, FORMAT_NAME, FORMAT_VERSION, what, "regenerate it with `resp data corridor`")
    require_keys(path, contents, ARRAY_FIELDS, what)
    try:
        config = CorridorDataConfig.from_json(header["config"])
        seed = int(header["seed"])
    except (KeyError, TypeError, ValueError) as err:
        raise FileFormatError(f"{path}: inconsistent {what} header ({type(err).__name__}: {err})") from None
    return CorridorDataset({k: contents[k] for k in ARRAY_FIELDS}, config, seed)


def to_scene_samples(dataset: CorridorDataset, dtype=np.float32) -> SceneSample:
    """The dataset as a batched ``SceneSample`` (leading axis n) with a one-step history (T = 1) and H = 1.

    Frame: centred on agent 1 (the ego, slot 0), x-axis along its velocity. ``future`` holds the positions after
    ``FUTURE_DT`` under the observed control; ``gamma_true`` the ground truth (``gamma_known`` all True).
    """
    states = dataset["states"].astype(np.float64)
    u, u_des = dataset["u"].astype(np.float64), dataset["u_des"].astype(np.float64)
    origin = states[:, 0, :2]
    yaw = np.arctan2(states[:, 0, 3], states[:, 0, 2])
    cos, sin = np.cos(yaw), np.sin(yaw)
    # Rows of R(yaw)^T: world -> ego frame.
    rot = np.stack([np.stack([cos, sin], -1), np.stack([-sin, cos], -1)], -2)  # (n, 2, 2)

    def to_local(vec):
        return np.einsum("nab,nkb->nka", rot, vec)

    pos = to_local(states[..., :2] - origin[:, None])
    vel = to_local(states[..., 2:])
    local_states = np.concatenate([pos, vel], -1)
    local_u, local_u_des = to_local(u), to_local(u_des)
    present = dataset["present"].astype(bool)
    n, n_agents = present.shape
    heading = np.arctan2(vel[..., 1], vel[..., 0])
    history = np.concatenate(
        [np.full((n, n_agents, 1), AGENT_TYPE_VEHICLE, np.float64), local_states, heading[..., None]], -1
    )[:, None]
    future = np.asarray(dynamics_step(local_states, local_u, FUTURE_DT))[:, None, :, :2]
    desired = DesiredContext(
        desired_speed=dataset["desired_speed"].astype(dtype),
        heading=heading.astype(dtype),
        recent_accel=local_u_des.astype(dtype),
        yaw_rate=np.zeros((n, n_agents), dtype),
    )
    return SceneSample(
        history=history.astype(dtype),
        history_mask=present[:, None],
        states=local_states.astype(dtype),
        present=present,
        radii=dataset["radii"].astype(dtype),
        u=local_u.astype(dtype),
        u_des=local_u_des.astype(dtype),
        desired=desired,
        future=future.astype(dtype),
        future_mask=present[:, None],
        gamma_true=dataset["gamma"].astype(dtype),
        gamma_known=np.ones((n, n_agents), bool),
        ego_origin=origin.astype(dtype),
        ego_yaw=yaw.astype(dtype),
    )
