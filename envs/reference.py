"""Reference pursuers: scripted policies of the true game state (docs/environment.md).

Policies are pure functions ``policy(cfg, params, gs) -> action [3]`` in [-1, 1] for one
env (vmap for a batch; jittable). They read the true state, so they are references to
compare learners against, not learners.

- :func:`lead_pursuit`: aim at a predicted intercept point; turn the heading onto its
  azimuth and the flight-path angle onto its elevation (a lateral acceleration turned
  into n_z and bank mu); manage speed with n_x (slow for a hard turn, fast when aligned,
  gentle at short range); and keep the flight-path angle inside limits from which the
  aircraft can still level off outside the floor's and ceiling's danger bands.
- :func:`shield`: the lead action filtered by an H-step look-ahead with the true model
  (obstacles moving per their velocity, the failure margin g): if following the lead
  policy for H steps would enter the failure set, fly instead the best safe candidate
  plan (the 15 library manoeuvres, each held for H steps, or flown for one step and
  then followed by the lead policy), or the safest when none is safe.
- :func:`rollout` / :func:`rollout_from`: a batch of single episodes (no auto-reset)
  in one jitted scan, with outcome counts and optionally one episode's path.

    cfg = envs.EnvConfig(scenario="spheres_paper", evader="flee")
    params = envs.make_params(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), 1000)
    result = rollout(cfg, params, shield_policy(8), keys)
    result.success.mean(), (result.danger_steps == 0).mean()
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import struct

from envs import core
from envs.dynamics import (
    N_MANOEUVRES,
    Aircraft,
    Control,
    G,
    control_to_action,
    integrate,
    library,
    wrap_angle,
)
from envs.obstacles import Obstacles, nearest_distance
from envs.params import EnvConfig, EnvParams

_DEG = math.pi / 180.0
# Flight-path angles [rad] tried when finding the steepest one the aircraft can still
# level off from within the available height (see `_gamma_limit`).
_GAMMA_GRID = tuple(i * 2.5 * _DEG for i in range(33))  # 0 .. 80 deg
# Shield candidates: besides being held for the whole horizon, the library manoeuvres are
# flown for this many steps and then the lead policy. (Adding 2 changed zero-danger by
# less than 1 point in 500 spheres_paper episodes, at 1.5x the cost.)
HOLD_STEPS = (1,)


@struct.dataclass
class LeadGains:
    """Tuning of :func:`lead_pursuit` (traced floats, so a sweep can vmap over them).

    tau_turn [s]: time to rotate the heading onto the aim azimuth and the flight-path
    angle onto the aim elevation. lead_cap [s]: the longest intercept prediction. v_turn, v_fast
    [m/s] (times speed_scale): commanded speed at a large and at no heading error;
    slow_angle [rad]: the heading error at which v_turn is commanded. v_close [m/s]
    (times speed_scale): the commanded speed over the evader's speed at short range
    (r_close [m]) to limit overshoot. tau_speed [s]: speed-hold time constant.
    floor_margin, ceiling_margin [m]: extra height kept off the danger bands.
    n_pull [g]: the normal load assumed for pulling out of a dive (a climb is pushed over
    at n_z = 0); t_react [s]: the delay before levelling off begins. gamma_cap [rad]:
    the steepest commanded climb or dive.
    """

    tau_turn: jax.Array = 1.0
    lead_cap: jax.Array = 2.0
    v_turn: jax.Array = 160.0
    v_fast: jax.Array = 400.0
    slow_angle: jax.Array = 40.0 * _DEG
    v_close: jax.Array = 200.0
    r_close: jax.Array = 2000.0
    tau_speed: jax.Array = 2.0
    floor_margin: jax.Array = 50.0
    ceiling_margin: jax.Array = 250.0
    n_pull: jax.Array = 6.0
    t_react: jax.Array = 1.5
    gamma_cap: jax.Array = 60.0 * _DEG


DEFAULT_GAINS = LeadGains()


def _unit(x, y, z):
    n = jnp.sqrt(x**2 + y**2 + z**2)
    inv = 1.0 / jnp.maximum(n, 1e-6)
    return x * inv, y * inv, z * inv, n


def intercept_time(rx, ry, rz, evx, evy, evz, v_p) -> jax.Array:
    """Smallest t >= 0 [s] with |r + v_e t| = v_p t (r [m] pursuer -> evader, v_e [m/s]
    the evader's velocity, v_p [m/s] the pursuer's speed); inf when there is none."""
    a = v_p**2 - (evx**2 + evy**2 + evz**2)
    b = rx * evx + ry * evy + rz * evz
    c = rx**2 + ry**2 + rz**2
    disc = b**2 + a * c
    root = (b + jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(jnp.abs(a) > 1e-6, a, 1e-6)
    ok = (disc >= 0.0) & (a > 1e-6) & (root >= 0.0)
    return jnp.where(ok, root, jnp.inf)


def _gamma_limit(height, v, n_load, t_react) -> jax.Array:
    """The steepest flight-path angle magnitude [rad] from which the aircraft levels off
    within `height` [m] at speed v [m/s]: the reaction travel v sin(gamma) t_react plus
    the arc flown at normal load n_load [g] (n_load > 1: pulling out of a dive,
    dz = v^2/g ln((n - cos gamma)/(n - 1)); n_load = 0: pushing over from a climb with
    n_z = 0, dz = -v^2/g ln(cos gamma)). Negative (asks to turn away) when height < 0."""
    grid = jnp.asarray(_GAMMA_GRID, jnp.float32)
    cos = jnp.cos(grid)
    arc = jnp.where(
        n_load > 1.0,
        jnp.log((n_load - cos) / jnp.maximum(n_load - 1.0, 1e-3)),
        -jnp.log(jnp.maximum(cos, 1e-3)),
    )
    need = v**2 / G * arc + v * jnp.sin(grid) * t_react
    steepest = jnp.max(jnp.where(need <= height, grid, 0.0))
    recover = -jnp.clip(-height / 500.0, 0.0, 1.0) * 20.0 * _DEG
    return jnp.where(height >= 0.0, steepest, recover)


def lead_control(
    params: EnvParams, p: Aircraft, e: Aircraft, gains: LeadGains = DEFAULT_GAINS
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The lead-pursuit overloads (n_x, n_z, mu) for pursuer `p` against evader `e`,
    inside the action bounds (scalars)."""
    s = params.speed_scale
    v_max = params.v_max_pursuer * s
    rx, ry, rz = e.x - p.x, e.y - p.y, e.z - p.z
    evx, evy, evz = e.velocity()
    # Intercept point at the speed the pursuer will roughly hold.
    t_go = jnp.minimum(intercept_time(rx, ry, rz, evx, evy, evz, p.v), gains.lead_cap)
    ax, ay, az, _ = _unit(rx + evx * t_go, ry + evy * t_go, rz + evz * t_go)
    # Altitude protection: clip the aim line's elevation into [gamma_lo, gamma_hi].
    floor_h = p.z - (params.z_floor + params.h_alt + gains.floor_margin)
    ceil_h = (params.z_ceiling - params.h_alt - gains.ceiling_margin) - p.z
    gamma_lo = -_gamma_limit(floor_h, p.v, gains.n_pull, gains.t_react)
    gamma_hi = _gamma_limit(ceil_h, p.v, 0.0, gains.t_react)
    elev_raw = jnp.arcsin(jnp.clip(az, -1.0, 1.0))
    elev = jnp.clip(elev_raw, gamma_lo, gamma_hi)
    near_ceiling = (elev_raw > gamma_hi) | (p.gamma > gamma_hi)
    elev = jnp.clip(elev, -gains.gamma_cap, gains.gamma_cap)
    # Decoupled turn: the horizontal part rotates the heading onto the aim azimuth, the
    # vertical part the flight-path angle onto the (clipped) aim elevation, each within
    # tau_turn. (A 3D turn towards a target behind would pull over the top, which the
    # +-80 deg flight-path clip of the model blocks.)
    sg, cg = jnp.sin(p.gamma), jnp.cos(p.gamma)
    horizontal = jnp.sqrt(ax**2 + ay**2)
    psi_aim = jnp.where(horizontal > 1e-6, jnp.arctan2(ax, ay), p.psi)
    d_psi = wrap_angle(psi_aim - p.psi)
    d_gamma = elev - p.gamma
    a_right = p.v * cg * d_psi / gains.tau_turn
    a_up = p.v * d_gamma / gains.tau_turn
    cos_th = jnp.cos(elev) * cg * jnp.cos(d_psi) + jnp.sin(elev) * sg
    theta = jnp.arccos(jnp.clip(cos_th, -1.0, 1.0))  # angle between velocity and aim line
    # (n_z, mu) from g n_z cos mu = a_up + g cos gamma, g n_z sin mu = a_right. The
    # vertical part is served first when the load limit binds. n_z >= 0 and |mu| <= mu_max
    # cannot push below zero g: a net downward demand banks to mu_max and serves the
    # horizontal part alone, or, below the ceiling's limit, pushes over at n_z = 0.
    a_max = params.nz_hi * G
    a_v = jnp.minimum(a_up + G * cg, a_max)
    a_h_lim = jnp.sqrt(jnp.maximum(a_max**2 - jnp.maximum(a_v, 0.0) ** 2, 0.0))
    a_h = jnp.clip(a_right, -a_h_lim, a_h_lim)
    push = a_v < 0.0
    mu_up = jnp.clip(jnp.arctan2(a_h, a_v), -params.mu_max, params.mu_max)
    mu = jnp.where(push, jnp.sign(a_h) * params.mu_max, mu_up)
    n_up = (a_v * jnp.cos(mu) + a_h * jnp.sin(mu)) / G
    n_push = jnp.abs(a_h) / (G * jnp.sin(params.mu_max))
    n_push = jnp.where(near_ceiling, 0.0, n_push)
    n_z = jnp.clip(jnp.where(push, n_push, n_up), params.nz_lo, params.nz_hi)
    # Speed: slow for a hard turn, fast when aligned, close in gently at short range.
    r = jnp.sqrt(rx**2 + ry**2 + rz**2)
    blend = jnp.clip(theta / gains.slow_angle, 0.0, 1.0)
    v_des = gains.v_fast * s + (gains.v_turn * s - gains.v_fast * s) * blend
    v_near = e.v + gains.v_close * s
    v_des = jnp.where(r < gains.r_close, jnp.minimum(v_des, v_near), v_des)
    v_des = jnp.clip(v_des, params.v_min * s, v_max)
    n_x = jnp.clip(sg + (v_des - p.v) / (G * gains.tau_speed), params.nx_lo, params.nx_hi)
    return n_x, n_z, mu


def _to_action(params: EnvParams, n_x, n_z, mu) -> jax.Array:
    return control_to_action(
        n_x, n_z, mu, (params.nx_lo, params.nx_hi), (params.nz_lo, params.nz_hi), params.mu_max
    )


def lead_pursuit(
    cfg: EnvConfig, params: EnvParams, gs: core.GameState, gains: LeadGains = DEFAULT_GAINS
) -> jax.Array:
    """Scripted speed-managed lead pursuit with altitude protection: action [3] in [-1, 1]."""
    del cfg
    return _to_action(params, *lead_control(params, gs.pursuer, gs.evader, gains))


# --------------------------------------------------------------------------- shield


def _step_aircraft(cfg: EnvConfig, params: EnvParams, ac: Aircraft, u: Control, v_max):
    s = params.speed_scale
    return integrate(ac, u, params.dt, cfg.substeps, params.v_min * s, v_max * s)


def _margin(cfg: EnvConfig, params: EnvParams, p: Aircraft, obs: Obstacles | None):
    d = nearest_distance(p.x, p.y, p.z, obs) if obs is not None else jnp.float32(1.0e9)
    return core.failure_margin(p.z, d, params)


def _evader_guess(e: Aircraft, index: jax.Array) -> Control:
    """The evader's control in the look-ahead: its current library manoeuvre held."""
    nx, nz, mu = library()
    return Control.from_overloads(nx[index], nz[index], mu[index])


def _broadcast(tree, n: int):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), tree)


@struct.dataclass
class _Plan:
    """Look-ahead carry of a batch of candidate plans [K]; the evader's predicted state is
    the same for every plan (it holds its manoeuvre whatever the pursuer does), so it is
    carried once."""

    pursuer: Aircraft
    evader: Aircraft
    worst_g: jax.Array


def _plan_step(
    cfg: EnvConfig,
    params: EnvParams,
    plan: _Plan,
    k: jax.Array,
    first: Control,
    hold: tuple[int, ...],
    lead_rows: tuple[int, ...],
    u_e: Control,
    obs: Obstacles | None,
    gains: LeadGains,
) -> _Plan:
    """Look-ahead step k (0-based) of every plan [K]. The lead policy is computed only for
    `lead_rows`, the plans that fly it within the horizon (hold < horizon); the others
    keep their first control (a row's numbers do not depend on the rows beside it)."""
    u_p = first
    if lead_rows:
        rows = jnp.asarray(lead_rows, jnp.int32)
        pursuers = jax.tree.map(lambda a: a[rows], plan.pursuer)
        u_lead = Control.from_overloads(
            *jax.vmap(lambda p: lead_control(params, p, plan.evader, gains))(pursuers)
        )
        use_first = k < jnp.asarray([hold[i] for i in lead_rows], jnp.int32)
        flown = jax.tree.map(lambda a, b: jnp.where(use_first, a[rows], b), first, u_lead)
        u_p = jax.tree.map(lambda a, b: a.at[rows].set(b), first, flown)
    p = _step_aircraft(cfg, params, plan.pursuer, u_p, params.v_max_pursuer)
    e = _step_aircraft(cfg, params, plan.evader, u_e, params.v_max_evader)
    obs_k = None if obs is None else obs.moved(params.dt * (k + 1))
    worst = jnp.maximum(plan.worst_g, _margin(cfg, params, p, obs_k))
    return _Plan(pursuer=p, evader=e, worst_g=worst)


def lookahead(
    cfg: EnvConfig,
    params: EnvParams,
    gs: core.GameState,
    first: Control,
    hold: tuple[int, ...],
    horizon: int,
    gains: LeadGains = DEFAULT_GAINS,
) -> tuple[jax.Array, jax.Array]:
    """Simulate K candidate plans for `horizon` steps with the true model: plan i flies
    control `first[i]` for its first `hold[i]` >= 1 steps (Python ints, K of them), then
    the lead policy re-planned on the predicted state. The evader holds its current
    manoeuvre (one predicted path for every plan); obstacles move per their velocity.
    Returns (max g over the step ends [K], range [m] to the evader at the horizon [K])."""
    hold = tuple(int(h) for h in hold)
    if min(hold) < 1:
        raise ValueError(f"lookahead hold={hold!r}: every entry must be >= 1")
    lead_rows = tuple(i for i, h in enumerate(hold) if h < horizon)
    obs = gs.obstacles if cfg.has_obstacles else None
    plan = _Plan(
        pursuer=_broadcast(gs.pursuer, len(hold)),
        evader=gs.evader,
        worst_g=jnp.full((len(hold),), -1.0, jnp.float32),
    )
    u_e = _evader_guess(gs.evader, gs.evader_index)

    def body(plan: _Plan, k):
        return _plan_step(cfg, params, plan, k, first, hold, lead_rows, u_e, obs, gains), None

    plan, _ = jax.lax.scan(body, plan, jnp.arange(horizon))
    p, e = plan.pursuer, plan.evader
    r = jnp.sqrt((e.x - p.x) ** 2 + (e.y - p.y) ** 2 + (e.z - p.z) ** 2)
    return plan.worst_g, r


def candidate_controls(
    params: EnvParams, lead: tuple, horizon: int
) -> tuple[Control, jax.Array, jax.Array]:
    """The shield's candidate plans [K = 1 + 15 (1 + len(HOLD_STEPS)) = 31]: the lead
    policy followed (index 0); each library manoeuvre (bank clipped to +-mu_max) held for
    the whole horizon (1..15); each flown for HOLD_STEPS steps and then followed by the
    lead policy. `lead` is the lead action's (n_x, n_z, mu). Returns (first control [K],
    steps it is held (K Python ints), first actions [K, 3])."""
    nx, nz, mu = library(params.mu_max)
    holds = (horizon, *HOLD_STEPS)
    n_x = jnp.concatenate([lead[0][None]] + [nx] * len(holds))
    n_z = jnp.concatenate([lead[1][None]] + [nz] * len(holds))
    mu = jnp.concatenate([lead[2][None]] + [mu] * len(holds))
    hold = (1,) + tuple(h for h in holds for _ in range(N_MANOEUVRES))
    return Control.from_overloads(n_x, n_z, mu), hold, _to_action(params, n_x, n_z, mu)


def shield_decision(
    cfg: EnvConfig,
    params: EnvParams,
    gs: core.GameState,
    horizon: int = 5,
    gains: LeadGains = DEFAULT_GAINS,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`shield` with its reasons: (action [3], the picked plan's index into
    :func:`candidate_controls` (0: the lead action), the lead plan's max g over the
    look-ahead). `horizon` is a Python int >= 1 (the look-ahead is unrolled by scan)."""
    if int(horizon) < 1:
        raise ValueError(f"shield horizon={horizon!r} must be >= 1")
    lead = lead_control(params, gs.pursuer, gs.evader, gains)
    first, hold, actions = candidate_controls(params, lead, int(horizon))
    worst, r_end = lookahead(cfg, params, gs, first, hold, horizon, gains)
    safe = worst <= 0.0
    best_safe = jnp.argmin(jnp.where(safe, r_end, jnp.inf))
    safest = jnp.argmin(worst)
    pick = jnp.where(safe[0], 0, jnp.where(jnp.any(safe), best_safe, safest))
    return actions[pick], pick, worst[0]


def shield(
    cfg: EnvConfig,
    params: EnvParams,
    gs: core.GameState,
    horizon: int = 5,
    gains: LeadGains = DEFAULT_GAINS,
) -> jax.Array:
    """The lead action, unless following the lead policy for `horizon` steps would enter
    the failure set (g > 0 at a look-ahead step end). Then: among the candidate plans
    (:func:`candidate_controls`) that stay out of it, the one ending nearest the
    predicted evader; if none does, the one with the smallest max g. Action [3] in
    [-1, 1]."""
    return shield_decision(cfg, params, gs, horizon, gains)[0]


def shield_policy(horizon: int, gains: LeadGains = DEFAULT_GAINS):
    """`shield` with a fixed horizon, as a ``policy(cfg, params, gs)`` for :func:`rollout`
    (the same object for the same horizon and default gains, so rollout compiles once)."""
    if gains is DEFAULT_GAINS:
        return _shield_policy(int(horizon))
    return functools.partial(shield, horizon=int(horizon), gains=gains)


@functools.lru_cache(maxsize=32)
def _shield_policy(horizon: int):
    return functools.partial(shield, horizon=horizon)


# --------------------------------------------------------------------------- rollout


@struct.dataclass
class Trace:
    """One episode's path over T = `steps` steps: states (GameState with leading axis
    [T + 1], index 0 the start), actions [T, 3], pursuer and evader positions [T + 1, 3]
    [m], range [T + 1] [m], g [T + 1] and alive [T + 1] (True up to and including the
    state that ended the episode; later entries repeat the frozen state)."""

    states: core.GameState
    actions: jax.Array
    pursuer: jax.Array
    evader: jax.Array
    range: jax.Array
    g: jax.Array
    alive: jax.Array


@struct.dataclass
class RolloutResult:
    """Per-episode outcome [B]: success (capture), crash, truncated (neither within the
    step limit), danger_steps (steps whose end state has g > 0), steps (steps taken),
    min_range [m], min_d_obs [m] (nearest approach to an obstacle surface); `trace` of
    one episode or None."""

    success: jax.Array
    crash: jax.Array
    truncated: jax.Array
    danger_steps: jax.Array
    steps: jax.Array
    min_range: jax.Array
    min_d_obs: jax.Array
    trace: Trace | None = None


@struct.dataclass
class _Runner:
    state: core.GameState
    done: jax.Array
    success: jax.Array
    crash: jax.Array
    danger_steps: jax.Array
    steps: jax.Array
    min_range: jax.Array
    min_d_obs: jax.Array


def _freeze(live: jax.Array, new, old):
    """`new` where live [B], else `old` (any pytree with leading batch axis)."""
    b = live.shape[0]
    return jax.tree.map(
        lambda n, o: jnp.where(live.reshape((b,) + (1,) * (n.ndim - 1)), n, o), new, old
    )


def _trace_point(cfg: EnvConfig, params: EnvParams, gs: core.GameState):
    """(state, pursuer xyz [3], evader xyz [3], range, g) of one env."""
    info = core.outcome(cfg, params, gs)
    p, e = gs.pursuer, gs.evader
    return gs, jnp.stack([p.x, p.y, p.z]), jnp.stack([e.x, e.y, e.z]), info.range, info.g


@functools.lru_cache(maxsize=64)
def _make_rollout(cfg: EnvConfig, policy, steps: int, trace_index: int | None):
    def run(params: EnvParams, gs: core.GameState) -> RolloutResult:
        b = gs.t.shape[0]
        start = jax.vmap(lambda s: core.outcome(cfg, params, s))(gs)
        false_b = jnp.zeros((b,), bool)
        runner = _Runner(
            state=gs, done=false_b, success=false_b, crash=false_b,
            danger_steps=jnp.zeros((b,), jnp.int32), steps=jnp.zeros((b,), jnp.int32),
            min_range=start.range, min_d_obs=start.d_obs,
        )  # fmt: skip

        def body(runner: _Runner, _):
            action = jax.vmap(lambda s: policy(cfg, params, s))(runner.state)
            nxt, _, _, info = jax.vmap(lambda s, a: core.step(cfg, params, s, a))(
                runner.state, action
            )
            live = ~runner.done
            runner = _Runner(
                state=_freeze(live, nxt, runner.state),
                done=runner.done | (live & (info.terminated | info.truncated)),
                success=runner.success | (live & info.success),
                crash=runner.crash | (live & info.crash),
                danger_steps=runner.danger_steps + (live & info.danger),
                steps=runner.steps + live,
                min_range=jnp.where(live, jnp.minimum(runner.min_range, info.range),
                                    runner.min_range),
                min_d_obs=jnp.where(live, jnp.minimum(runner.min_d_obs, info.d_obs),
                                    runner.min_d_obs),
            )  # fmt: skip
            out = None
            if trace_index is not None:
                one = jax.tree.map(lambda a: a[trace_index], runner.state)
                out = (*_trace_point(cfg, params, one), action[trace_index], live[trace_index])
            return runner, out

        runner, out = jax.lax.scan(body, runner, None, length=steps)
        trace = None
        if trace_index is not None:
            first = _trace_point(cfg, params, jax.tree.map(lambda a: a[trace_index], gs))
            cat = lambda a0, rest: jnp.concatenate([a0[None], rest])  # noqa: E731
            states, pursuer, evader, rng, g = (
                jax.tree.map(cat, a0, rest) for a0, rest in zip(first, out[:5], strict=True)
            )
            trace = Trace(
                states=states, actions=out[5], pursuer=pursuer, evader=evader, range=rng, g=g,
                alive=cat(jnp.ones((), bool), out[6]),
            )  # fmt: skip
        return RolloutResult(
            success=runner.success, crash=runner.crash,
            truncated=~(runner.success | runner.crash), danger_steps=runner.danger_steps,
            steps=runner.steps, min_range=runner.min_range, min_d_obs=runner.min_d_obs,
            trace=trace,
        )  # fmt: skip

    return jax.jit(run)


@functools.lru_cache(maxsize=16)
def _make_reset(cfg: EnvConfig):
    return jax.jit(jax.vmap(lambda params, k: core.reset(cfg, params, k), in_axes=(None, 0)))


def _resolve(env_or_cfg, params: EnvParams | None) -> tuple[EnvConfig, EnvParams]:
    if isinstance(env_or_cfg, EnvConfig):
        if params is None:
            raise ValueError("rollout with an EnvConfig needs params")
        return env_or_cfg, params
    return env_or_cfg.config, env_or_cfg.params if params is None else params


def rollout(
    env_or_cfg,
    params: EnvParams | None,
    policy,
    keys: jax.Array,
    steps: int = 200,
    trace_index: int | None = None,
) -> RolloutResult:
    """Run one episode per key (raw PRNGKeys [B, 2], each reset with core.reset) for at
    most `steps` steps with ``policy(cfg, params, gs) -> action [3]``, in one jitted
    scan. No auto-reset: an episode that ends (capture, crash or the env's step limit)
    stays frozen and its later steps are ignored. `env_or_cfg` is an
    :class:`envs.PursuitEnv` (params None uses its own) or an :class:`EnvConfig`. With
    `trace_index`, also returns that episode's path. Compiled once per (config, policy
    object, steps, trace_index)."""
    cfg, params = _resolve(env_or_cfg, params)
    keys = jnp.asarray(keys)
    if keys.ndim != 2 or keys.shape[-1] != 2:
        raise ValueError(f"keys must be raw PRNGKeys [B, 2], got shape {keys.shape}")
    states = _make_reset(cfg)(params, keys)
    return rollout_from(cfg, params, policy, states, steps, trace_index)


def rollout_from(
    env_or_cfg,
    params: EnvParams | None,
    policy,
    states: core.GameState,
    steps: int = 200,
    trace_index: int | None = None,
) -> RolloutResult:
    """:func:`rollout` from given start states (a GameState with leading batch axis [B])."""
    cfg, params = _resolve(env_or_cfg, params)
    b = jnp.shape(states.t)
    if len(b) != 1:
        raise ValueError(f"states must have one leading batch axis, got t of shape {b}")
    if trace_index is not None and not 0 <= trace_index < b[0]:
        raise ValueError(f"trace_index={trace_index} is outside the batch of {b[0]}")
    if int(steps) < 1:
        raise ValueError(f"steps={steps!r} must be >= 1")
    return _make_rollout(cfg, policy, int(steps), trace_index)(params, states)
