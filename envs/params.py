"""Static env configuration, traced env parameters, scenarios and curriculum
(docs/environment.md 2.7).

`EnvConfig` holds what fixes array shapes or program structure (Python values,
hashable). `EnvParams` holds everything a sweep or a curriculum changes; it is a
pytree of arrays, so levels and grid points share one compiled program and can be
vmapped over.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers

import jax
import jax.numpy as jnp
from flax import struct

SCENARIOS = ("pursuit", "spheres_paper", "spheres", "cylinders", "mixed", "dynamic")
EVADERS = ("flee", "advantage", "straight", "circle", "random")
# `evader = "mix"`: each episode's evader is one of these, drawn at reset (uniform, or by
# `EnvConfig.mix_weights`) and acting exactly as that kind alone; `circle` is left out, so
# one evader stays unseen by a training that uses the mix (docs/environment.md 2.2)
EVADER_MIX = ("flee", "advantage", "straight", "random")
PAPER_SPHERES = 5
# The pursuer's start altitudes [m] (docs/environment.md 2.1, drawn in envs.core): they must lie
# outside the altitude danger band, or an episode could start in danger.
PURSUER_START_Z = (4500.0, 5500.0)
# Curriculum levels (n_obstacles, speed_scale) in the `mixed` scenario (paper §4.2).
CURRICULUM = ((2, 0.6), (4, 0.8), (8, 1.0), (12, 1.0))


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings: obstacle slots, sub-steps, scenario layout and evader kind."""

    scenario: str = "pursuit"
    evader: str = "flee"
    max_obstacles: int = 16
    substeps: int = 4
    evader_every: int = 1
    evader_hold: int = 5
    # `evader = "mix"` only: the weights of EVADER_MIX's kinds at reset (empty: uniform)
    mix_weights: tuple[float, ...] = ()

    @property
    def has_obstacles(self) -> bool:
        return self.scenario != "pursuit" and self.max_obstacles > 0


@struct.dataclass
class EnvParams:
    """Traced parameters (SI units). Defaults follow docs/environment.md."""

    dt: jax.Array
    n_obstacles: jax.Array
    speed_scale: jax.Array
    max_steps: jax.Array
    d_safe: jax.Array
    d_success: jax.Array
    z_floor: jax.Array
    z_ceiling: jax.Array
    h_alt: jax.Array
    sensing_range: jax.Array
    v_min: jax.Array
    v_max_pursuer: jax.Array
    v_max_evader: jax.Array
    nx_lo: jax.Array
    nx_hi: jax.Array
    nz_lo: jax.Array
    nz_hi: jax.Array
    mu_max: jax.Array
    evader_z_lo: jax.Array
    evader_z_hi: jax.Array
    paper_radius: jax.Array
    sphere_radius_lo: jax.Array
    sphere_radius_hi: jax.Array
    cylinder_radius_lo: jax.Array
    cylinder_radius_hi: jax.Array
    cylinder_top_lo: jax.Array
    cylinder_top_hi: jax.Array
    obstacle_speed_lo: jax.Array
    obstacle_speed_hi: jax.Array
    w_dist: jax.Array
    w_angle: jax.Array
    w_bound: jax.Array
    w_range: jax.Array
    shaping_gamma: jax.Array
    success_bonus: jax.Array
    crash_penalty: jax.Array


DEFAULTS: dict[str, float] = {
    "dt": 1.0,
    "n_obstacles": 0,
    "speed_scale": 1.0,
    "max_steps": 200,
    "d_safe": 1000.0,
    "d_success": 300.0,
    "z_floor": 1000.0,
    "z_ceiling": 12000.0,
    "h_alt": 500.0,
    "sensing_range": 6000.0,
    "v_min": 50.0,
    "v_max_pursuer": 400.0,
    "v_max_evader": 200.0,
    "nx_lo": -1.0,
    "nx_hi": 2.0,
    "nz_lo": 0.0,
    "nz_hi": 8.0,
    "mu_max": math.acos(1.0 / 8.0),
    "evader_z_lo": 1400.0,
    "evader_z_hi": 11600.0,
    "paper_radius": 500.0,
    "sphere_radius_lo": 400.0,
    "sphere_radius_hi": 800.0,
    "cylinder_radius_lo": 300.0,
    "cylinder_radius_hi": 700.0,
    "cylinder_top_lo": 4000.0,
    "cylinder_top_hi": 12000.0,
    "obstacle_speed_lo": 30.0,
    "obstacle_speed_hi": 80.0,
    "w_dist": 0.5,
    "w_angle": 0.25,
    "w_bound": 1.0,
    "w_range": 1.0,
    "shaping_gamma": 0.99,
    "success_bonus": 200.0,
    "crash_penalty": -250.0,
}
INT32_MAX = 2**31 - 1  # traced int fields and step counters are int32
FLOAT32_MAX = 3.4028234663852886e38  # traced float fields are float32
_INT_FIELDS = ("n_obstacles", "max_steps")
_POSITIVE = (
    "dt", "speed_scale", "max_steps", "d_safe", "d_success", "h_alt", "sensing_range", "v_min",
    "v_max_pursuer", "v_max_evader", "mu_max", "paper_radius", "sphere_radius_lo",
    "sphere_radius_hi", "cylinder_radius_lo", "cylinder_radius_hi", "cylinder_top_lo",
    "cylinder_top_hi",
)  # fmt: skip
_ORDERED = (
    ("nx_lo", "nx_hi"), ("nz_lo", "nz_hi"), ("z_floor", "z_ceiling"), ("v_min", "v_max_evader"),
    ("v_min", "v_max_pursuer"), ("sphere_radius_lo", "sphere_radius_hi"),
    ("cylinder_radius_lo", "cylinder_radius_hi"), ("cylinder_top_lo", "cylinder_top_hi"),
    ("obstacle_speed_lo", "obstacle_speed_hi"), ("evader_z_lo", "evader_z_hi"),
)  # fmt: skip
# Scenario presets: overrides of DEFAULTS.
SCENARIO_DEFAULTS: dict[str, dict[str, float]] = {
    "pursuit": {"n_obstacles": 0},
    "spheres_paper": {"n_obstacles": PAPER_SPHERES},
    "spheres": {"n_obstacles": 8},
    "cylinders": {"n_obstacles": 8},
    "mixed": {"n_obstacles": 8},
    "dynamic": {"n_obstacles": 8},
}


def suggest(name: str, allowed) -> str:
    """' (did you mean X?)' for the closest allowed name, or ''."""
    close = difflib.get_close_matches(name, list(allowed), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _check_choice(key: str, value: str, allowed) -> None:
    if value not in allowed:
        raise ValueError(
            f"{key}={value!r} is not one of {', '.join(allowed)}{suggest(str(value), allowed)}"
        )


def validate_config(cfg: EnvConfig) -> None:
    """Raise ValueError naming the setting when `cfg` is out of range."""
    _check_choice("scenario", cfg.scenario, SCENARIOS)
    _check_choice("evader", cfg.evader, (*EVADERS, "mix"))
    for key, lo in (("max_obstacles", 0), ("substeps", 1), ("evader_every", 1), ("evader_hold", 1)):
        value = getattr(cfg, key)
        if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= INT32_MAX:
            raise ValueError(f"{key}={value!r} must be an integer in [{lo}, {INT32_MAX}]")
    _check_mix_weights(cfg)


def _check_mix_weights(cfg: EnvConfig) -> None:
    w = cfg.mix_weights
    if not w:
        return
    if cfg.evader != "mix":
        raise ValueError(f"mix_weights={w!r} needs evader='mix' (it is {cfg.evader!r})")
    ok = len(w) == len(EVADER_MIX) and all(
        isinstance(x, numbers.Real) and not isinstance(x, bool) and 0.0 <= x < math.inf for x in w
    )
    if not ok or sum(w) <= 0.0:
        kinds = ", ".join(EVADER_MIX)
        raise ValueError(f"mix_weights={w!r} must be {len(EVADER_MIX)} finite weights >= 0 "
                         f"(one per kind of {kinds}) with a positive sum")  # fmt: skip


def _as_float(value: numbers.Real) -> float:
    """float(value), or +-inf for an integer too large for a float (10**400)."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def validate_params(cfg: EnvConfig, values: dict[str, float]) -> None:
    """Raise ValueError naming the parameter when a value is out of its allowed range:
    int fields must be integers in their range (int32 at most), every other field a finite
    float32."""
    limit = (
        min(cfg.max_obstacles, PAPER_SPHERES)
        if cfg.scenario == "spheres_paper"
        else (cfg.max_obstacles)
    )
    if cfg.scenario == "pursuit":
        limit = 0
    int_ranges = {"n_obstacles": (0, limit), "max_steps": (1, INT32_MAX)}
    for key, value in values.items():
        x = _as_float(value)
        if key in int_ranges:
            lo, hi = int_ranges[key]
            if not (math.isfinite(x) and x == math.floor(x) and lo <= value <= hi):
                where = (
                    f" for scenario {cfg.scenario!r} with max_obstacles={cfg.max_obstacles}"
                    if key == "n_obstacles"
                    else ""
                )
                raise ValueError(f"{key}={value!r} must be an integer in [{lo}, {hi}]{where}")
        elif not abs(x) <= FLOAT32_MAX:  # NaN, +-inf, or inf once rounded to float32
            raise ValueError(f"{key}={value!r} must be finite (|{key}| <= {FLOAT32_MAX:.4g})")
    for key in _POSITIVE:
        if not values[key] > 0:
            raise ValueError(f"{key}={values[key]!r} must be > 0")
    for lo, hi in _ORDERED:
        if not values[lo] <= values[hi]:
            raise ValueError(f"{lo}={values[lo]!r} must be <= {hi}={values[hi]!r}")
    z_lo, z_hi = PURSUER_START_Z
    if values["z_floor"] + values["h_alt"] > z_lo:
        raise ValueError(
            f"z_floor + h_alt = {values['z_floor'] + values['h_alt']!r} must be <= {z_lo} m "
            "(the lowest pursuer start), else an episode can start in the altitude danger band"
        )
    if values["z_ceiling"] - values["h_alt"] < z_hi:
        raise ValueError(
            f"z_ceiling - h_alt = {values['z_ceiling'] - values['h_alt']!r} must be >= {z_hi} m "
            "(the highest pursuer start), else an episode can start in the altitude danger band"
        )
    if not 0 < values["mu_max"] < math.pi / 2:
        raise ValueError(f"mu_max={values['mu_max']!r} must be in (0, pi/2)")
    if values["obstacle_speed_lo"] < 0:
        raise ValueError(f"obstacle_speed_lo={values['obstacle_speed_lo']!r} must be >= 0")
    if values["crash_penalty"] > 0:
        raise ValueError(f"crash_penalty={values['crash_penalty']!r} must be <= 0")


def _validated_fields(cfg: EnvConfig, values: dict, changed) -> dict[str, jax.Array]:
    """The arrays of the `changed` fields of `values` (every field's value), once every
    value is a number in its range."""
    unknown = [k for k in changed if k not in DEFAULTS]
    if unknown:
        k = unknown[0]
        raise ValueError(f"unknown env parameter {k!r}{suggest(k, DEFAULTS)}")
    for key, value in values.items():
        if isinstance(value, bool) or not isinstance(value, numbers.Real):  # NumPy scalars too
            raise ValueError(f"{key}={value!r} must be a number")
    validate_params(cfg, values)
    return {k: jnp.asarray(values[k], jnp.int32 if k in _INT_FIELDS else jnp.float32)
            for k in changed}  # fmt: skip


def make_params(cfg: EnvConfig, **overrides: float) -> EnvParams:
    """Validated EnvParams for `cfg`: DEFAULTS, then the scenario preset, then overrides."""
    validate_config(cfg)
    values = {**DEFAULTS, **SCENARIO_DEFAULTS[cfg.scenario], **overrides}
    return EnvParams(**_validated_fields(cfg, values, values))


def override_params(cfg: EnvConfig, params: EnvParams, **overrides: float) -> EnvParams:
    """`params` (scalar fields) with some fields replaced, validated as `make_params`
    validates (e.g. a curriculum level's params with more obstacles)."""
    now = {k: getattr(params, k).item() for k in DEFAULTS}
    return params.replace(**_validated_fields(cfg, {**now, **overrides}, overrides))


def curriculum_params(params: EnvParams, level: int) -> EnvParams:
    """`params` at curriculum level `level` (0-based) of CURRICULUM."""
    if not 0 <= level < len(CURRICULUM):
        raise ValueError(f"curriculum level={level!r} must be in [0, {len(CURRICULUM) - 1}]")
    n, scale = CURRICULUM[level]
    return params.replace(
        n_obstacles=jnp.asarray(n, jnp.int32), speed_scale=jnp.asarray(scale, jnp.float32)
    )


def stack_params(items: list[EnvParams]) -> EnvParams:
    """Stack several EnvParams along a new leading axis (for vmap over levels or a grid)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)
