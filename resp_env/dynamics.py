"""2-D double-integrator dynamics, exact under a zero-order hold.

State per agent ``x = [px, py, vx, vy]`` (shape ``(..., 4)``), control ``u = [ax, ay]`` (shape ``(..., 2)``).
Every function broadcasts over leading axes, so ``(n_agents, 4)`` and ``(batch, n_agents, 4)`` both work; no vmap
is needed.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

DEFAULT_DT = 0.1


def step(state: Float[Array, "... 4"], control: Float[Array, "... 2"], dt: float = DEFAULT_DT) -> Float[Array, "... 4"]:
    """Advance by ``dt`` holding ``control`` constant: exact, since the system is linear and time invariant."""
    pos, vel = state[..., :2], state[..., 2:]
    new_pos = pos + vel * dt + 0.5 * control * dt**2
    new_vel = vel + control * dt
    return jnp.concatenate([new_pos, new_vel], axis=-1)


def control_from_states(
    state: Float[Array, "... 4"], next_state: Float[Array, "... 4"], dt: float = DEFAULT_DT
) -> Float[Array, "... 2"]:
    """The constant control that takes ``state`` to ``next_state``'s velocity in ``dt`` (inverse of ``step``)."""
    return (next_state[..., 2:] - state[..., 2:]) / dt


def clip_control(
    control: Float[Array, "... 2"], lower: Float[Array, "... 2"], upper: Float[Array, "... 2"]
) -> Float[Array, "... 2"]:
    """Per-component box ``U_i = [lower, upper]``."""
    return jnp.clip(control, lower, upper)


def rollout(state: Float[Array, "... 4"], controls: Float[Array, "T ... 2"], dt: float = DEFAULT_DT) -> Float[Array, "T ... 4"]:
    """States after each of ``T`` held controls (the initial state is not included)."""
    import jax

    def body(x, u):
        nxt = step(x, u, dt)
        return nxt, nxt

    _, states = jax.lax.scan(body, state, controls)
    return states
