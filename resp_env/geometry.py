"""Vehicle footprints as discs for the pairwise CBF rows (``resp_env.cbf``).

A 4.5 m x 1.8 m car is poorly covered by one disc of radius half its width (0.9 m: the ends stick out by
1.35 m) and over-covered by the disc through its corners (2.42 m: two cars side by side in adjacent lanes,
3.5 m apart, would "overlap"). ``GEOMETRIES``:

- ``"half_width"``: one disc of radius ``W / 2`` (inscribed; the historical default of the scene caches).
- ``"equal_area"``: one *inflated* disc of the footprint's area, ``r = sqrt(L W / pi)`` (1.60 m for 4.5 x 1.8).
- ``"covering"``: one disc through the corners, ``r = sqrt(L^2 + W^2) / 2``.
- ``"discs2"`` / ``"discs3"``: K = 2 or 3 equal discs centred along the heading at ``(k + 1/2) L / K - L / 2``
  (k = 0..K-1), each covering its ``L / K`` slice: ``r = sqrt((W / 2)^2 + (L / (2K))^2)`` (1.44 m / 1.17 m for
  4.5 x 1.8). The CBF row of a pair is taken between its closest discs (``pair_rows(..., offsets=...)``).

Agents without a size (pedestrians, bicycles, files without length/width) get ``default_radius`` and all their
discs at the centre. NumPy and JAX arrays both work (``xp``-generic).
"""

from __future__ import annotations

import numpy as np

GEOMETRIES = ("half_width", "equal_area", "covering", "discs2", "discs3")


def n_discs(geometry: str) -> int:
    """Discs per agent of ``geometry`` (1 for the single-disc kinds)."""
    check_geometry(geometry)
    return {"discs2": 2, "discs3": 3}.get(geometry, 1)


def check_geometry(geometry: str) -> None:
    if geometry not in GEOMETRIES:
        raise ValueError(f"unknown vehicle geometry {geometry!r}; choose one of {', '.join(GEOMETRIES)}")


def disc_radius(length, width, geometry: str, default_radius: float = 0.5):
    """Radius of each of an agent's discs (m) from ``length, width (...)`` (m; NaN where unknown)."""
    xp = _xp(length, width)
    k = n_discs(geometry)
    if geometry == "half_width":
        radius = 0.5 * width
    elif geometry == "equal_area":
        radius = xp.sqrt(length * width / np.pi)
    elif geometry == "covering":
        radius = 0.5 * xp.sqrt(length**2 + width**2)
    else:
        radius = xp.sqrt((0.5 * width) ** 2 + (0.5 * length / k) ** 2)
    return xp.where(xp.isfinite(radius) & (radius > 0), radius, default_radius)


def disc_offsets(heading, length, geometry: str):
    """Disc centres relative to the agent centre, world frame: ``heading, length (...)`` -> ``(..., K, 2)``.

    Agents with an unknown length (NaN) get all discs at their centre."""
    xp = _xp(heading, length)
    k = n_discs(geometry)
    along = (np.arange(k) + 0.5) / k - 0.5  # fraction of the length, centred
    length = xp.where(xp.isfinite(length), length, 0.0)
    shift = length[..., None] * along  # (..., K)
    direction = xp.stack([xp.cos(heading), xp.sin(heading)], axis=-1)  # (..., 2)
    return shift[..., None] * direction[..., None, :]


def _xp(*arrays):
    if any(type(a).__module__.startswith("jax") for a in arrays):
        import jax.numpy as jnp

        return jnp
    return np
