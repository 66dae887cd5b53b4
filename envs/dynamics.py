"""3-DOF point-mass aircraft model (docs/environment.md 2.1), structure-of-arrays.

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
TWO_PI = 2.0 * math.pi

# The authors' 15-manoeuvre library (n_x, n_z, mu), in docs/environment.md 2.2 order.
_A4 = math.acos(1.0 / 4.0)
_A8 = math.acos(1.0 / 8.0)
MANOEUVRES = (
    (0.0, 4.0, -_A4), (1.5, 1.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 1.0, 0.0), (0.0, 4.0, _A4),
    (0.0, 4.0, 0.0), (0.0, 4.0, math.pi), (2.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 8.0, _A8),
    (2.0, 8.0, _A8), (-1.0, 8.0, _A8), (0.0, 8.0, -_A8), (2.0, 8.0, -_A8), (-1.0, 8.0, -_A8),
)  # fmt: skip
N_MANOEUVRES = len(MANOEUVRES)


# Fast float32 trigonometry. XLA's CPU sin, cos and arccos are scalar library calls
# (about 8-13 ns and 30 ns an element here, against 0.3 ns for a multiply-add); these
# polynomial forms vectorise and fuse. Accuracy against float64: sin/cos <= 1e-7 abs
# (about 1.5 ulp) for |x| < 1e4, arccos <= 4.3e-7 abs (within 2 ulp of pi).
# Both are jitted: an env step calls them hundreds of times (sub-steps, candidates,
# look-ahead), and a nested jit is traced once per input shape instead of at every call
# (XLA inlines it: the compiled program and its numbers are unchanged; docs/performance.md).
_TWO_OVER_PI = 2.0 / math.pi
_PIO2 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)  # Cody-Waite pi/2
_SIN = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)  # Cephes sinf on |r| <= pi/4
_COS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)  # Cephes cosf
_ACOS = (  # Abramowitz-Stegun 4.4.46: acos(x) = sqrt(1 - x) p(x) on [0, 1], |error| <= 2e-8
    1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046,
    0.0308918810, -0.0170881256, 0.0066700901, -0.0012624911,
)  # fmt: skip


@jax.jit
def sin_cos(x) -> tuple[jax.Array, jax.Array]:
    """(sin x, cos x) in float32, x [rad]: reduction by multiples k of pi/2 (three-part
    Cody-Waite, exact for |k| < 2^16), minimax polynomials on [-pi/4, pi/4], then the
    quadrant k mod 4 picks and signs them."""
    x = jnp.asarray(x, jnp.float32)
    k = jnp.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    z = r * r
    s = r + r * z * (_SIN[0] + z * (_SIN[1] + z * _SIN[2]))
    c = 1.0 - 0.5 * z + z * z * (_COS[0] + z * (_COS[1] + z * _COS[2]))
    q = k.astype(jnp.int32) & 3
    odd = (q & 1) == 1
    sin = jnp.where(odd, c, s)
    cos = jnp.where(odd, s, c)
    return jnp.where(q >= 2, -sin, sin), jnp.where((q == 1) | (q == 2), -cos, cos)


@jax.jit
def arccos(x) -> jax.Array:
    """arccos x [rad] in float32 for x in [-1, 1] (A-S 4.4.46, pi - acos(-x) for x < 0)."""
    x = jnp.asarray(x, jnp.float32)
    a = jnp.abs(x)
    p = jnp.float32(_ACOS[-1])
    for coef in _ACOS[-2::-1]:
        p = p * a + coef
    r = jnp.sqrt(jnp.maximum(1.0 - a, 0.0)) * p
    return jnp.where(x < 0.0, jnp.float32(math.pi) - r, r)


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
        sg, cg = sin_cos(self.gamma)
        sp, cp = sin_cos(self.psi)
        vh = self.v * cg
        return vh * sp, vh * cp, self.v * sg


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
        s, c = sin_cos(mu)
        return Control(n_x=n_x, nz_cos=n_z * c, nz_sin=n_z * s)


def library(mu_max: float | jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The manoeuvre library as (n_x, n_z, mu) arrays [15]; bank clipped to +-mu_max if given."""
    table = jnp.asarray(MANOEUVRES, dtype=jnp.float32)
    mu = table[:, 2]
    if mu_max is not None:
        mu = jnp.clip(mu, -mu_max, mu_max)
    return table[:, 0], table[:, 1], mu


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap an angle [rad] into [-pi, pi) (exactly a itself when already inside)."""
    w = a - TWO_PI * jnp.floor((a + jnp.pi) * (1.0 / TWO_PI))
    w = jnp.where(w < -jnp.pi, w + TWO_PI, w)  # float32 rounding at the two ends
    return jnp.where(w >= jnp.pi, w - TWO_PI, w)


def euler_substep(
    ac: Aircraft, u: Control, h: jax.Array, v_min: jax.Array, v_max: jax.Array
) -> Aircraft:
    """One explicit-Euler sub-step of length h [s]: derivatives at the current state,
    then every variable updated, then V clipped to [v_min, v_max], gamma to +-80 deg
    and psi wrapped."""
    sg, cg = sin_cos(ac.gamma)
    sp, cp = sin_cos(ac.psi)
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
    """One full step of dt [s] in `substeps` Euler sub-steps with a constant control. A
    `lax.fori_loop` materialises the state between sub-steps (XLA's CPU fusion would
    otherwise recompute an unrolled chain inside every consumer)."""
    h = dt / substeps
    return jax.lax.fori_loop(0, substeps, lambda _, a: euler_substep(a, u, h, v_min, v_max), ac)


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
