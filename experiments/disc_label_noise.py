"""How much of the discriminator's held-out danger is decided by the state it sees?

The discriminator's held-out rows are states s_t of the frozen pursuit policy's rollouts
under Gaussian action noise (`disc.rollout_noise`), and a row's label is whether danger
(g > 0) comes within n steps, y_n(s_t) > 0, along that one noisy continuation. Where the
noise decides the outcome, no function of s_t can tell the label; the best possible
switch thresholds the true danger probability p(s_t). This script estimates that bound:

- states drawn uniformly from each curriculum level's noisy rollouts (as stage 2 draws
  its held-out rows: `rollout_envs` auto-resetting envs, `rollout_steps` steps),
- from each state, K continuations of n steps under the same policy and noise (a
  continuation ends at capture or crash; one that reaches the step limit first is not a
  valid row, as in the window targets),
- draw 0 is the row's label; p(s) is estimated from draws 1..K-1,
- the least missed danger at false alarm <= 10% of three scores on the same rows: the
  oracle max(g(s) > 0, p(s)), the trained discriminator's max(g, max_k D_k) at stage 2's
  31 thresholds, and the same at every threshold.

With `--noise 0` the continuations are deterministic (p is 0 or 1, the bound is 0): the
labels the deterministic pursuit policy (evaluation's) would give.

    python experiments/disc_label_noise.py [--store experiments/results/reproduce_full]
        [--seeds 0,1] [--states 4096] [--draws 32] [--noise 0.1]

Reads the reproduction store's msmar entry (its stage 1 and 2), trains nothing.
"""

import argparse
import functools
import json

import msmar_jax  # noqa: F401  (first: its pinned XLA settings act only before JAX starts)

# isort: split
import jax
import jax.numpy as jnp
import numpy as np

import envs
from msmar_jax.cli import DEFAULT_CONFIG
from msmar_jax.methods.msmar import discriminator as disc
from msmar_jax.methods.msmar.disc_scores import FALSE_ALARM_BUDGET, trade_off


def noisy_action(policy, obs, key, noise):
    a = policy(obs)
    return jnp.clip(a + noise * jax.random.normal(key, a.shape), -1.0, 1.0)


def start_states(env, params, policy, key, n_envs, steps, noise, n_states):
    """`n_states` states drawn uniformly from a noisy auto-reset rollout (time x envs)."""
    k_reset, k_run, k_pick = jax.random.split(key, 3)
    state = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(k_reset, n_envs))

    def body(state, k):
        action = noisy_action(policy, state.obs, k, noise)
        nxt, _ = jax.vmap(lambda s, a: envs.auto_reset_step(env, s, a, params))(state, action)
        return nxt, state

    _, states = jax.lax.scan(body, state, jax.random.split(k_run, steps))
    flat = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), states)
    idx = jax.random.choice(k_pick, steps * n_envs, (n_states,), replace=False)
    return jax.tree.map(lambda a: a[idx], flat)


def continuation(env, params, policy, n, noise, state, key):
    """One continuation of n steps from `state`: (danger within n steps, valid, the step
    j of the first danger (n + 1 if none), and whether an obstacle (not an altitude
    bound) made that first danger)."""

    def obstacle_made(st):
        return (params.d_safe - st.metrics["d_obs"]) / params.d_safe >= st.metrics["g"]

    def body(carry, xs):
        st, worst, ended, cut, first, by_obstacle = carry
        k, j = xs
        nxt = env.step(st, noisy_action(policy, st.obs[None], k, noise)[0], params)
        live = ~(ended | cut)
        new = live & (nxt.metrics["g"] > 0) & (first > n)
        first = jnp.where(new, j, first)
        by_obstacle = jnp.where(new, obstacle_made(nxt), by_obstacle)
        worst = jnp.where(live, jnp.maximum(worst, nxt.metrics["g"]), worst)
        ended = ended | (live & (nxt.info["terminated"] > 0))
        cut = cut | (live & (nxt.info["truncated"] > 0))
        return (nxt, worst, ended, cut, first, by_obstacle), None

    now = state.metrics["g"] > 0
    init = (state, state.metrics["g"], jnp.zeros((), bool), jnp.zeros((), bool),
            jnp.where(now, 0, n + 1), now & obstacle_made(state))  # fmt: skip
    xs = (jax.random.split(key, n), jnp.arange(1, n + 1))
    (_, worst, ended, cut, first, by_obstacle), _ = jax.lax.scan(body, init, xs)
    return worst > 0, ended | ~cut, first, by_obstacle


def least_missed_all_thresholds(score, danger):
    """The least missed danger over every threshold with false alarm <= the budget."""
    order = np.argsort(-score, kind="stable")
    s, d = score[order], danger[order]
    fired_d, fired_s = np.cumsum(d), np.cumsum(~d)
    last = np.r_[s[1:] != s[:-1], True]  # thresholds between distinct scores only
    fa = fired_s[last] / max(int((~d).sum()), 1)
    missed = 1.0 - fired_d[last] / max(int(d.sum()), 1)
    ok = fa <= FALSE_ALARM_BUDGET
    return float(min(missed[ok].min(), 1.0)) if ok.any() else 1.0


def one_seed(cfg, params, seed, n_states, draws, noise, key):
    env, actor, dc = cfg.train_env(), cfg.pursuit.actor(), cfg.disc
    pick = lambda tree: jax.tree.map(lambda a: a[seed], tree)  # noqa: E731
    policy = functools.partial(actor.apply, pick(params["pursuit"]))
    d_params = pick(params["disc"])
    rows = {"label": [], "valid": [], "p": [], "g": [], "risk": [], "first": [],
            "by_obstacle": [], "level": []}  # fmt: skip
    for level, k in zip(cfg.levels, jax.random.split(key, len(cfg.levels)), strict=True):
        lp = cfg.level_params(level)
        k_s, k_c = jax.random.split(k)
        st = jax.jit(start_states, static_argnums=(0, 2, 4, 5, 7))(
            env, lp, policy, k_s, dc.rollout_envs, dc.rollout_steps, noise, n_states
        )
        cont = functools.partial(continuation, env, lp, policy, dc.n_heads, noise)
        over_draws = jax.vmap(cont, in_axes=(None, 0))
        run = jax.jit(jax.vmap(over_draws, in_axes=(0, 0)))
        keys = jax.random.split(k_c, n_states * draws).reshape(n_states, draws, -1)
        danger, valid, first, by_obstacle = jax.device_get(run(st, keys))  # [S, K]
        risk = jax.device_get(disc.risk(dc, d_params, st.obs, st.metrics["g"]))
        rest = valid[:, 1:]
        p = (danger[:, 1:] & rest).sum(1) / np.maximum(rest.sum(1), 1)
        rows["label"].append(danger[:, 0])
        rows["valid"].append(valid[:, 0] & (rest.sum(1) > 0))
        rows["p"].append(p)
        rows["g"].append(np.asarray(st.metrics["g"]))
        rows["risk"].append(np.asarray(risk))
        rows["first"].append(first[:, 0])
        rows["by_obstacle"].append(by_obstacle[:, 0])
        rows["level"].append(np.full(n_states, level))
    r = {k: np.concatenate(v) for k, v in rows.items()}
    v, y = r["valid"], r["label"]
    oracle = np.maximum((r["g"] > 0).astype(np.float64), r["p"])
    grid = trade_off(r["risk"][None], y[None], v[None])
    budget = f"missed_at_false_alarm_{FALSE_ALARM_BUDGET:g}"
    undecided = (r["p"] > 0) & (r["p"] < 1)
    # the discriminator's misses at its best threshold with false alarm <= the budget
    ok = np.asarray(grid["false_alarm"])[:, 0] <= FALSE_ALARM_BUDGET
    miss = np.asarray(grid["missed_danger"])[:, 0]
    eps = np.asarray(grid["epsilon"])[ok][np.argmin(miss[ok])]
    dy = v & y
    missed = dy & (r["risk"] <= eps)
    horizon = lambda sel: np.bincount(np.minimum(r["first"][sel], 16) // 4, minlength=5)  # noqa: E731
    misses = {
        "threshold": float(eps),
        "missed_rows": int(missed.sum()),
        "first_danger_step_quartiles_0-3_4-7_8-11_12-15_of_danger": horizon(dy).tolist(),
        "first_danger_step_quartiles_of_missed": horizon(missed).tolist(),
        "by_obstacle_of_danger": float(r["by_obstacle"][dy].mean()),
        "by_obstacle_of_missed": float(r["by_obstacle"][missed].mean()),
        "missed_by_level": [
            float(missed[r["level"] == lv].sum() / max(dy[r["level"] == lv].sum(), 1))
            for lv in cfg.levels
        ],  # fmt: skip
        "undecided_of_missed": float(undecided[missed].mean()),
    }
    return {
        "seed": seed,
        "rows": int(v.sum()),
        "danger_rows": int((y & v).sum()),
        "undecided_fraction": float(undecided[v].mean()),
        "undecided_fraction_of_danger": float(undecided[v & y].mean()),
        "oracle": least_missed_all_thresholds(oracle[v], y[v]),
        "disc_at_31_thresholds": grid[budget][0],
        "disc_at_every_threshold": least_missed_all_thresholds(r["risk"][v], y[v]),
        "disc_misses": misses,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", default="experiments/results/reproduce_full")
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--states", type=int, default=4096, help="start states per level")
    ap.add_argument("--draws", type=int, default=32, help="continuations per state")
    ap.add_argument("--noise", type=float, default=None, help="default: disc.rollout_noise")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args()
    from msmar_jax.runs import reproduce

    seeds = [int(s) for s in a.seeds.split(",")]
    cfg, params = reproduce.stored_entry(a.config, a.store, "msmar", max(seeds) + 1, a.set)
    noise = cfg.disc.rollout_noise if a.noise is None else a.noise
    for seed in seeds:
        key = jax.random.fold_in(jax.random.PRNGKey(20261224), seed)
        out = one_seed(cfg, params, seed, a.states, a.draws, noise, key)
        print(json.dumps({"noise": noise, **out}), flush=True)


if __name__ == "__main__":
    main()
