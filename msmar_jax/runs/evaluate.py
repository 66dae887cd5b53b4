"""Evaluation's rollouts (docs/metrics.md 3.7.1-3.7.2): a method's policies on held-out
keys shared by every method, per-episode quantities, and a trained run's evaluation
(its statistics are `evaluate_stats.py`, its tables `evaluate_format.py`). The switch
threshold and every other policy value are traced hyper values [R], so one compiled
call evaluates many thresholds (`evaluate_thresholds`)."""

from __future__ import annotations

import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np
import tqdm
from flax import struct

import envs
from envs import reference as scripted
from msmar_jax.core import targets
from msmar_jax.core.axis import over_runs
from msmar_jax.runs import evaluate_stats

EVAL_STREAM = 0x7E57  # held-out keys: fold_in(PRNGKey(EVAL_STREAM), block); training never uses it
# The held-out key blocks, named once: "test" reports, "validation" is where choices
# (epsilon, defaults) are made, "probe" is a policy's extra scenario (e.g. stage 1 in
# `pursuit`).
STREAMS = {"test": 0, "probe": 1, "validation": 2}
EVAL_BLOCK = 512  # evaluation episodes per compiled call (counted by msmar_jax.runs.memory)


def eval_keys(episodes: int, stream: str = "test") -> jax.Array:
    """Held-out reset keys [episodes] of a named stream (`STREAMS`), identical for every
    method (paired comparisons)."""
    block = STREAMS[stream]
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(EVAL_STREAM), block), episodes)


@struct.dataclass
class Episodes:
    """Per-episode results [E]: success, crash, danger steps, steps, minimum clearance
    d_obs [m], recovery steps, reach-avoid success (V(s_0) <= 0)."""

    success: jax.Array
    crash: jax.Array
    danger_steps: jax.Array
    steps: jax.Array
    min_clearance: jax.Array
    recovery_steps: jax.Array
    reach_avoid: jax.Array


def run_episodes(
    env: envs.PursuitEnv, params: envs.EnvParams, act, keys: jax.Array, max_steps: int,
    return_rows: bool = False,
) -> Episodes:  # fmt: skip
    """One episode per key; `act(obs [E, OBS], g [E]) -> (action [E, 3], recovery [E])`.
    A finished env stays frozen (its later steps are ignored). `return_rows`: also the
    per-step rows [T, E] (live, rec, l, g, danger, d_obs: the step's action was the
    recovery policy's; its end state's values), as (episodes, rows)."""
    state = jax.vmap(lambda k: env.reset(k, params))(keys)
    e = keys.shape[0]

    def body(carry, _):
        state, done = carry
        action, rec = act(state.obs, state.metrics["g"])
        stepped = jax.vmap(lambda s, a: env.step(s, a, params))(state, action)
        live = ~done
        state = jax.tree.map(
            lambda new, old: jnp.where(live.reshape((e,) + (1,) * (new.ndim - 1)), new, old),
            stepped, state,
        )  # fmt: skip
        row = {
            "live": live, "rec": rec & live, "l": state.metrics["l"], "g": state.metrics["g"],
            "danger": (stepped.metrics["danger"] > 0) & live, "d_obs": state.metrics["d_obs"],
        }  # fmt: skip
        return (state, done | (stepped.done > 0)), row

    start = {"l": state.metrics["l"], "g": state.metrics["g"], "d_obs": state.metrics["d_obs"]}
    (final, _), rows = jax.lax.scan(body, (state, jnp.zeros((e,), bool)), None, max_steps)
    l_seq = jnp.concatenate([start["l"][None], rows["l"]]).T  # [E, T+1], frozen after done
    g_seq = jnp.concatenate([start["g"][None], rows["g"]]).T
    value0 = targets.episode_reach_avoid_values(l_seq, g_seq)[:, 0]
    episodes = Episodes(
        success=final.metrics["success"] > 0,
        crash=final.metrics["crash"] > 0,
        danger_steps=jnp.sum(rows["danger"], axis=0),
        steps=jnp.sum(rows["live"], axis=0),
        min_clearance=jnp.minimum(start["d_obs"], jnp.min(rows["d_obs"], axis=0)),
        recovery_steps=jnp.sum(rows["rec"], axis=0),
        reach_avoid=value0 <= 0.0,
    )
    return (episodes, rows) if return_rows else episodes


def trace_episode(env: envs.PursuitEnv, params: envs.EnvParams, act, key: jax.Array,
                  max_steps: int) -> dict:  # fmt: skip
    """One episode's path for a picture: `act(obs [1, OBS], g [1]) -> (action [1, 3],
    recovery [1], risk [1])`. Returns host arrays over states t = 0..T (T the episode's
    steps): pursuer, evader [T+1, 3] [m], range, g, risk (of state t; NaN at T),
    recovery (the step ending at state t was the recovery policy's), and the start
    state's obstacles."""
    state = env.reset(key, params)

    def xyz(a):
        return jnp.stack([a.x, a.y, a.z])

    def body(carry, _):
        state, done = carry
        action, rec, risk = act(state.obs[None], state.metrics["g"][None])
        stepped = env.step(state, action[0], params)
        new = jax.tree.map(lambda n, o: jnp.where(done, o, n), stepped, state)
        gs = new.pipeline_state
        row = {"pursuer": xyz(gs.pursuer), "evader": xyz(gs.evader), "range": new.metrics["range"],
               "g": new.metrics["g"], "rec": rec[0], "risk": risk[0], "live": ~done,
               "success": new.metrics["success"], "crash": new.metrics["crash"]}  # fmt: skip
        return (new, done | (stepped.done > 0)), row

    _, rows = jax.lax.scan(body, (state, jnp.bool_(False)), None, max_steps)
    rows, gs0 = jax.device_get((rows, state.pipeline_state))
    n = int(np.sum(rows["live"]))  # steps taken
    return {
        "pursuer": np.vstack([np.asarray(xyz(gs0.pursuer))[None], rows["pursuer"][:n]]),
        "evader": np.vstack([np.asarray(xyz(gs0.evader))[None], rows["evader"][:n]]),
        "range": np.concatenate([[float(state.metrics["range"])], rows["range"][:n]]),
        "g": np.concatenate([[float(state.metrics["g"])], rows["g"][:n]]),
        "risk": np.concatenate([rows["risk"][:n], [np.nan]]),
        "recovery": np.concatenate([[False], rows["rec"][:n]]),
        "obstacles": gs0.obstacles,
        "success": bool(rows["success"][n - 1] > 0) if n else False,
        "crash": bool(rows["crash"][n - 1] > 0) if n else False,
    }


# ------------------------------------------------------------- a method's policies


def _policy_episodes(method, cfg, name: str, env, env_params, max_steps: int, params, hyper,
                     keys):  # fmt: skip
    act = functools.partial(method.policies[name].act, cfg, params, hyper)
    return run_episodes(env, env_params, act, keys, max_steps)


def evaluate_policy(
    method, cfg, params: dict, hyper, policy: str, *, episodes: int | None = None,
    scenario: str | None = None, evader: str | None = None, stream: str = "test",
    axis: str | None = None, level: int | None = None, outcomes: bool = False,
    env_overrides: dict | None = None,
) -> list[dict]:  # fmt: skip
    """Per-run aggregates of `policy` over `episodes` held-out episodes of `stream`
    (shared by every method and run); `outcomes`: (aggregates, each run's
    `evaluate_stats.seed_outcomes`). `params` {stage: result} and `hyper` (the traced
    values, e.g. the switch's epsilon) have a leading run axis [R]. `level`: the
    scenario at that curriculum level (envs.CURRICULUM); `env_overrides` {EnvParams
    field: value}, applied after the level (e.g. more obstacles than the last level's,
    up to the slots). Episodes run in blocks of
    EVAL_BLOCK (memory), each block one compiled call for all runs."""
    if policy not in method.policies:
        raise ValueError(f"policy={policy!r} must be one of {', '.join(method.policies)}")
    env = cfg.eval_env(scenario, evader)
    env_params = env.params if level is None else envs.curriculum_params(env.params, level)
    if env_overrides:
        env_params = envs.override_params(env.config, env_params, **env_overrides)
    keys = eval_keys(episodes or cfg.eval_episodes, stream)
    needed = {k: params[k] for k in method.policies[policy].stages}
    one = functools.partial(_policy_episodes, method, cfg, policy, env, env_params,
                            int(env.params.max_steps))  # fmt: skip
    run = jax.jit(over_runs(one, (0, 0, None), axis or cfg.runs_axis))
    starts = range(0, keys.shape[0], EVAL_BLOCK)
    bar = tqdm.tqdm(starts, desc=f"evaluate {policy}", unit="block", file=sys.stderr,
                    disable=len(starts) < 2, leave=False)  # fmt: skip
    parts = [jax.device_get(run(needed, hyper, keys[i : i + EVAL_BLOCK])) for i in bar]
    result = jax.tree.map(lambda *a: np.concatenate(a, axis=1), *parts)
    runs = jax.tree.leaves(needed)[0].shape[0]
    dt = float(env.params.dt)
    each = [jax.tree.map(lambda a, i=i: a[i], result) for i in range(runs)]
    aggregates = [evaluate_stats.seed_aggregates(ep, dt) for ep in each]
    if outcomes:
        return aggregates, [evaluate_stats.seed_outcomes(ep) for ep in each]
    return aggregates


def evaluate_thresholds(method, cfg, params: dict, hyper, thresholds, **kw) -> list[list[dict]]:
    """The method's thresholded policy (`method.threshold`) at every threshold of
    `thresholds` [T] for each of the R runs of `params`, in ONE compiled call per block
    of episodes (T x R runs; the threshold is a traced value, so nothing recompiles per
    threshold). Returns, per threshold, the R runs' aggregates."""
    policy, part, field = method.threshold
    t, runs = len(thresholds), jax.tree.leaves(params)[0].shape[0]
    params, hyper = jax.tree.map(lambda a: jnp.concatenate([a] * t), (params, hyper))
    eps = jnp.repeat(jnp.asarray(thresholds, jnp.float32), runs)
    hyper = {**hyper, part: hyper[part].replace(**{field: eps})}
    per_run = evaluate_policy(method, cfg, params, hyper, policy, **kw)
    return [per_run[i * runs : (i + 1) * runs] for i in range(t)]


def probe(method, cfg, params: dict, hyper, spec, evader: str) -> tuple[list[dict], dict]:
    """A probe (`base.Probe`): the policy in the probe's scenario against `evader`, per
    run, and the scripted reference on the same held-out keys (stream "probe")."""
    learned = evaluate_policy(method, cfg, params, hyper, spec.policy, scenario=spec.scenario,
                              evader=evader, stream="probe")  # fmt: skip
    env = cfg.eval_env(spec.scenario, evader)
    keys = eval_keys(cfg.eval_episodes, "probe")
    ref = scripted.rollout(env.config, env.params, spec.reference, keys, int(env.params.max_steps))
    return learned, {
        "success_rate": float(jnp.mean(ref.success)),
        "crash_rate": float(jnp.mean(ref.crash)),
    }


def evaluate_run(method, cfg, params: dict, runs) -> dict:
    """The evaluation of a trained run (evaluation.json): every policy of the method on
    the test keys, the paired difference, and the probes."""
    both = {name: evaluate_policy(method, cfg, params, runs.hyper, name, outcomes=True)
            for name in method.policies}  # fmt: skip
    per = {name: b[0] for name, b in both.items()}
    out = {
        "scenario": cfg.eval_scenario, "evader": cfg.eval_evader,
        "epsilon": method.threshold_values(runs.hyper),
        "methods": [evaluate_stats.method_record(p.record, per[name], cfg.eval_episodes)
                    for name, p in method.policies.items()],
    }  # fmt: skip
    if method.paired is not None:
        a, b = method.paired
        name = f"{method.policies[a].record}_minus_{method.policies[b].record}"
        out[name] = evaluate_stats.paired(per[a], per[b], both[a][1], both[b][1])
    for spec in method.probes:
        entry = {}
        for evader in spec.evaders(cfg):
            learned, ref = probe(method, cfg, params, runs.hyper, spec, evader)
            entry[evader] = {
                spec.label: evaluate_stats.summarise(learned, cfg.eval_episodes),
                "per_seed_success": [s["success_rate"] for s in learned],
                spec.reference_label: ref,
            }
        out[spec.key] = entry
    return out
