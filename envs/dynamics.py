"""3-DOF point-mass aircraft model (DESIGN.md §2.1), structure-of-arrays.

Every field of :class:`Aircraft` has the same shape (a scalar per env, or a
leading candidate axis such as [15]); no size-3 minor axes appear, which is
what makes the step fast on CPU.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

G = 9.81
GAMMA_MAX = math.radians(80.0)

# The authors' 15-manoeuvre library (n_x, n_z, mu), in DESIGN.md §2.2 order.
_A4 = math.acos(1.0 / 4.0)
_A8 = math.acos(1.0 / 8.0)
MANOEUVRES = (
    (0.0, 4.0, -_A4), (1.5, 1.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 1.0, 0.0), (0.0, 4.0, _A4),
    (0.0, 4.0, 0.0), (0.0, 4.0, math.pi), (2.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 8.0, _A8),
    (2.0, 8.0, _A8), (-1.0, 8.0, _A8), (0.0, 8.0, -_A8), (2.0, 8.0, -_A8), (-1.0, 8.0, -_A8),
)  # fmt: skip
N_MANOEUVRES = len(MANOEUVRES)


@struct.dataclass
class Aircraft:
    """Position x, y, z [m] (x east, y north, z up), speed v [m/s], flight-path
    angle gamma [rad] (positive climbing) and heading psi [rad] (from +y towards +x)."""

    x: jax.Array
    y: jax.Array
    z: jax.Array
    v: jax.Array
    gamma: jax.Array
    psi: jax.Array

    def velocity(self) -> tuple[jax.Array, jax.Array, jax.Array]:
        """World-frame velocity components [m/s]."""
        cg = jnp.cos(self.gamma)
        return self.v * cg * jnp.sin(self.psi), self.v * cg * jnp.cos(self.psi), self.v * jnp.sin(
            self.gamma
        )


@struct.dataclass
class Control:
    """Tangential overload n_x, and the normal overload split by bank angle mu into
    its vertical part n_z cos(mu) and its horizontal part n_z sin(mu). Precomputing
    the split keeps trigonometry of mu out of the sub-step loop."""

    n_x: jax.Array
    nz_cos: jax.Array
    nz_sin: jax.Array

    @staticmethod
    def from_overloads(n_x: jax.Array, n_z: jax.Array, mu: jax.Array) -> Control:
        return Control(n_x=n_x, nz_cos=n_z * jnp.cos(mu), nz_sin=n_z * jnp.sin(mu))


def library(mu_max: float | jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The manoeuvre library as (n_x, n_z, mu) arrays [15]; bank clipped to +-mu_max if given."""
    table = jnp.asarray(MANOEUVRES, dtype=jnp.float32)
    mu = table[:, 2]
    if mu_max is not None:
        mu = jnp.clip(mu, -mu_max, mu_max)
    return table[:, 0], table[:, 1], mu


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap an angle [rad] into [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def euler_substep(
    ac: Aircraft, u: Control, h: jax.Array, v_min: jax.Array, v_max: jax.Array
) -> Aircraft:
    """One explicit-Euler sub-step of length h [s]: derivatives at the current state,
    then every variable updated, then V clipped to [v_min, v_max], gamma to +-80 deg
    and psi wrapped."""
    sg, cg = jnp.sin(ac.gamma), jnp.cos(ac.gamma)
    sp, cp = jnp.sin(ac.psi), jnp.cos(ac.psi)
    dv = G * (u.n_x - sg)
    dgamma = (G / ac.v) * (u.nz_cos - cg)
    dpsi = G * u.nz_sin / (ac.v * cg)
    vh = ac.v * cg
    return Aircraft(
        x=ac.x + h * vh * sp,
        y=ac.y + h * vh * cp,
        z=ac.z + h * ac.v * sg,
        v=jnp.clip(ac.v + h * dv, v_min, v_max),
        gamma=jnp.clip(ac.gamma + h * dgamma, -GAMMA_MAX, GAMMA_MAX),
        psi=wrap_angle(ac.psi + h * dpsi),
    )


def integrate(
    ac: Aircraft, u: Control, dt: jax.Array, substeps: int, v_min: jax.Array, v_max: jax.Array
) -> Aircraft:
    """One full step of dt [s] in `substeps` Euler sub-steps with a constant control."""
    h = dt / substeps
    for _ in range(substeps):
        ac = euler_substep(ac, u, h, v_min, v_max)
    return ac


def action_to_control(
    action: jax.Array, nx_range: tuple, nz_range: tuple, mu_max: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Map a pursuer action [..., 3], clipped to [-1, 1], to (n_x, n_z, mu): affine maps
    onto [nx_lo, nx_hi] and [nz_lo, nz_hi] and mu = mu_max * a2."""
    a = jnp.clip(action, -1.0, 1.0)
    nx_lo, nx_hi = nx_range
    nz_lo, nz_hi = nz_range
    n_x = nx_lo + (a[..., 0] + 1.0) * 0.5 * (nx_hi - nx_lo)
    n_z = nz_lo + (a[..., 1] + 1.0) * 0.5 * (nz_hi - nz_lo)
    return n_x, n_z, mu_max * a[..., 2]


def control_to_action(
    n_x: jax.Array, n_z: jax.Array, mu: jax.Array, nx_range: tuple, nz_range: tuple, mu_max
) -> jax.Array:
    """Inverse of :func:`action_to_control`, clipped to [-1, 1]: [..., 3]."""
    nx_lo, nx_hi = nx_range
    nz_lo, nz_hi = nz_range
    a0 = 2.0 * (n_x - nx_lo) / (nx_hi - nx_lo) - 1.0
    a1 = 2.0 * (n_z - nz_lo) / (nz_hi - nz_lo) - 1.0
    a2 = mu / mu_max
    return jnp.clip(jnp.stack([a0, a1, a2], axis=-1), -1.0, 1.0)
