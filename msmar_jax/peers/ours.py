"""Our cell of `msmar bench peers`: stage 1's DDPG (the same `rollout.Step`, `act` and
compiled chunk `msmar train` runs: actor + Gaussian noise, auto-reset env step, replay
write, `updates_per_step` updates) at a peer shape, on the benchmark's env, for R runs
sharing one compiled call (runs_axis "vmap" or "map", as `msmar train`)."""

from __future__ import annotations

import time

from msmar_jax.peers.shapes import Shape, make_env


def ddpg_config(shape: Shape, max_obstacles: int):
    from msmar_jax.core import ddpg

    return ddpg.DDPGConfig(
        actor_hidden=shape.hidden, critic_hidden=shape.hidden, batch_size=shape.batch,
        buffer_capacity=shape.buffer, envs_per_seed=shape.envs,
        updates_per_step=shape.updates_per_step, encoder="flat", max_obstacles=max_obstacles,
    )  # fmt: skip


def chunk_function(shape: Shape, scenario: str, steps: int, axis: str, devices: int = 1):
    """(jitted chunk fn(runner [R], hyper [R], env params) -> (runner, metrics),
    init(keys) -> runner, the default traced hyper values, the env params). With
    `devices` > 1 the runs are sharded over that many devices as `msmar sweep
    --devices` shards them (`spec.PerDevice`: each device runs its own block of runs;
    the hyper values ride with the runs)."""
    import jax
    import jax.numpy as jnp

    from msmar_jax.core import ddpg, rollout
    from msmar_jax.core.axis import over_runs
    from msmar_jax.methods.msmar import pursuit

    env = make_env(scenario)
    cfg = ddpg_config(shape, env.config.max_obstacles)
    spec = rollout.Step(env, cfg, True, pursuit.act, pursuit.make_transition,
                        pursuit.learner_hyper, options=pursuit.Options(cfg.actor()))  # fmt: skip

    def one(runner, hyper, env_params):
        stage = {"pursuit": pursuit.PursuitHyper(hyper)}  # the spec's loss: no bc term
        return rollout.chunk(spec, steps, runner, {}, stage, env_params)

    fn = jax.jit(over_runs(one, (0, 0, None), axis), donate_argnums=0)
    if devices > 1:
        from msmar_jax.runs import spec as run_spec

        fn = run_spec.PerDevice(fn, run_spec.runs_mesh(devices))

    def init(keys):  # the learner's target params start as the params: own buffers for
        # them (the chunk donates the runner); the replay is not copied (a second copy
        # of 16 runs' replays at 182 features is 4.7 GB)
        runner = jax.vmap(lambda k: rollout.init_runner(k, env, cfg, env.params))(keys)
        return runner.replace(learner=jax.tree.map(jnp.copy, runner.learner))

    return fn, init, ddpg.Hyper.make(), env.params


def cell(shape: Shape, scenario: str, runs: int, steps: int, chunks: int,
         axis: str = "vmap", devices: int = 1) -> dict:  # fmt: skip
    """Compile (timed), fill every run's replay with one untimed chunk of learning steps
    (so the timed updates sample a replay that holds at least a batch), then time
    `chunks` chunks of `steps` env steps of all envs of every run."""
    import jax

    fn, init, hyper, params = chunk_function(shape, scenario, steps, axis, devices)
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    runner = init(keys)
    hyper = hyper.stack(runs)
    t = time.perf_counter()
    compiled = fn.lower(runner, hyper, params).compile()
    compile_s = time.perf_counter() - t
    runner, m = compiled(runner, hyper, params)
    jax.block_until_ready(m)
    before = int(runner.learner.updates.sum())
    t = time.perf_counter()
    for _ in range(chunks):
        runner, m = compiled(runner, hyper, params)
    jax.block_until_ready(m)
    wall = time.perf_counter() - t
    updates = int(runner.learner.updates.sum()) - before
    return {
        "env_steps": chunks * steps * shape.envs * runs,
        "updates": updates,
        "wall_s": wall,
        "compile_s": compile_s,
        "env_backend": "jax",
        "devices": devices,
        "axis": axis,
    }
