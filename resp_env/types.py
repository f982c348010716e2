"""Scene: the padded, fixed-shape description of agents that every scenario produces and the env consumes."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Bool, Float, Int


class Scene(eqx.Module):
    """One scene of up to N agent slots (padded; ``present`` says which slots hold an agent).

    - ``states (N, 4)``: ``[px, py, vx, vy]`` in m and m/s.
    - ``present (N,)``: slot occupied.
    - ``radii (N,)``: disc radius of each agent for the CBF (m).
    - ``route (N, W, 2)``: waypoints each agent follows; the last one is its goal/exit (m).
    - ``desired_speed (N,)``: target speed of the desired policy (m/s).
    - ``u_des (N, 2)``: the desired control when it is a constant (e.g. the corridor's constant acceleration).
    - ``agent_id (N,)``: integer id of the agent in the slot (-1 for empty slots); never reused within an episode.
    """

    states: Float[Array, "N 4"]
    present: Bool[Array, "N"]
    radii: Float[Array, "N"]
    route: Float[Array, "N W 2"]
    desired_speed: Float[Array, "N"]
    u_des: Float[Array, "N 2"]
    agent_id: Int[Array, "N"]

    @property
    def n_slots(self) -> int:
        return self.states.shape[-2]
