"""SceneSample: the fixed-shape training/evaluation example that both CVAEs consume.

One sample is one scene at a conditioning time T, seen from an ego agent (slot 0). A batch is the same pytree with
a leading batch axis ``B`` on every array. Real recordings (``training.data.interaction``), synthetic corridor
data and env rollouts all produce it, and learned policies rebuild it online from env states.

Frame: ego-centred, origin at the ego's position at T, x-axis along the ego's heading at T (``ego_origin``,
``ego_yaw`` map back to the world frame: ``world = R(ego_yaw) @ local + ego_origin``).

Shapes (T history steps, the last one is the conditioning time; N agent slots; H future steps):
- ``history (T, N, 6)``: per agent ``[type, x, y, vx, vy, psi]``; ``type`` 0 = vehicle, 1 = pedestrian/bicycle.
- ``history_mask (T, N)``: that agent was observed at that step.
- ``states (N, 4)``: ``[px, py, vx, vy]`` at T (same frame), the filter's state.
- ``present (N,)``: slot holds an agent observed at T.
- ``radii (N,)``: disc radius for the CBF (m).
- ``u (N, 2)``: observed control (acceleration) at T; ``u_des (N, 2)``: desired control at T.
- ``desired``: ``DesiredContext`` at T (fields ``(N,)`` / ``(N, 2)``), to recompute u_des during rollouts.
- ``future (H, N, 2)``, ``future_mask (H, N)``: ground-truth positions at T+1..T+H.
- ``gamma_true (N,)``, ``gamma_known (N,)``: ground-truth responsibility where known (synthetic data), else 0/False.
- ``ego_origin (2,)``, ``ego_yaw ()``: the frame.
- ``path (N, W, 2)``, ``path_mask (N, W)`` (optional, ``None`` when unknown): each agent's path ahead as a
  polyline in the same (ego) frame, e.g. the lane centreline sequence of a map; invalid waypoints are masked.
  The ``conflict_point`` CBF kind (``resp_env.conflict_point``) writes its rows at the crossings of these paths;
  an agent without a path (``None``, or fewer than two valid waypoints) gets no conflict-point row, only the
  kind's braking backstop. Both ``None`` or both arrays.
"""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Bool, Float

from resp_env.desired import DesiredContext

AGENT_TYPE_VEHICLE = 0
AGENT_TYPE_PEDESTRIAN = 1
HISTORY_FEATURES = ("type", "x", "y", "vx", "vy", "psi")


class SceneSample(eqx.Module):
    history: Float[Array, "*B T N 6"]
    history_mask: Bool[Array, "*B T N"]
    states: Float[Array, "*B N 4"]
    present: Bool[Array, "*B N"]
    radii: Float[Array, "*B N"]
    u: Float[Array, "*B N 2"]
    u_des: Float[Array, "*B N 2"]
    desired: DesiredContext
    future: Float[Array, "*B H N 2"]
    future_mask: Bool[Array, "*B H N"]
    gamma_true: Float[Array, "*B N"]
    gamma_known: Bool[Array, "*B N"]
    ego_origin: Float[Array, "*B 2"]
    ego_yaw: Float[Array, "*B"]
    path: Float[Array, "*B N W 2"] | None = None
    path_mask: Bool[Array, "*B N W"] | None = None

    def __check_init__(self) -> None:
        if (self.path is None) != (self.path_mask is None):
            raise ValueError("SceneSample.path and path_mask must both be given or both be None")
