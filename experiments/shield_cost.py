"""The H = 8 shield alone (`envs.reference.shield_decision`, the demonstrator stage 3
clones): milliseconds per 4,000 decisions, and the decisions saved for a bitwise check
of old code against new.

    python experiments/shield_cost.py OUT.npz [REPEATS]

States: 16 envs of the default config's stage-3 env at curriculum level 3 (full
profile), stepped 250 times under random actions from fixed keys; the decisions run as
250 vmapped batches of 16 in one compiled `lax.map`. Prints the compile seconds, the
median and least of REPEATS timed calls (after one untimed) and the share of decisions
that leave the lead action; OUT.npz holds (action, pick, lead worst g). Run old and new
code alternately, each in a fresh process (`PYTHONPATH` at a worktree for the old),
nothing else running; compare two OUT files with `numpy.array_equal`.
"""

import msmar_jax  # noqa: F401  (first: its pinned XLA settings act only before JAX starts)

# isort: split
import sys
import time

import jax
import numpy as np

from envs import core, reference
from msmar_jax.runs import config

ENVS, STEPS, HORIZON = 16, 250, 8


def states(cfg):
    env_cfg, params = cfg.recovery_env().config, cfg.level_params(3)
    start = jax.vmap(lambda k: core.reset(env_cfg, params, k))(
        jax.random.split(jax.random.PRNGKey(0), ENVS)
    )

    def roll(gs, k):
        a = jax.random.uniform(k, (ENVS, 3), minval=-1.0, maxval=1.0)
        return jax.vmap(lambda s, u: core.step(env_cfg, params, s, u)[0])(gs, a), gs

    keys = jax.random.split(jax.random.PRNGKey(1), STEPS)
    return env_cfg, params, jax.jit(lambda gs: jax.lax.scan(roll, gs, keys)[1])(start)


def main(out: str, repeats: int) -> None:
    cfg = config.load("experiments/configs/msmar.toml", "full", ("seeds=1",))
    env_cfg, params, batch = states(cfg)
    decide = jax.vmap(lambda s: reference.shield_decision(env_cfg, params, s, HORIZON))
    t = time.perf_counter()
    fn = jax.jit(lambda st: jax.lax.map(decide, st)).lower(batch).compile()
    compile_s = time.perf_counter() - t
    got = jax.block_until_ready(fn(batch))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        got = jax.block_until_ready(fn(batch))
        times.append(time.perf_counter() - t)
    np.savez(out, *[np.asarray(a) for a in got])
    times.sort()
    print(f"{out}: compile {compile_s:.1f} s, median {1e3 * times[len(times) // 2]:.1f} ms, "
          f"least {1e3 * times[0]:.1f} ms per {ENVS * STEPS} decisions, "
          f"off the lead {float((np.asarray(got[1]) != 0).mean()):.3f}")  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 7)
