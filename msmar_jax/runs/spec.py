"""The run axis (ARCHITECTURE.md rules 1-2): a run is (seed, traced hyper values); R runs
share every compiled call of a stage. Keys come from (seed, stage stream), never from a
run's position in the batch; with `axis = "map"` a run's numbers are bitwise those it
gets alone."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from msmar_jax.core.axis import over_runs


def seed_keys(seeds, stream: int) -> jax.Array:
    """Training keys [R] of one stage: fold_in(PRNGKey(seed), stream) for each seed."""
    seeds = jnp.asarray(seeds)
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), stream))(seeds)


def stack(trees: list):
    """One pytree with a leading run axis [R] from R pytrees of the same structure."""
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *trees)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """R runs of one method and config group: their seeds and their traced hyper values
    [R] ({stage or policy part: values}, `Method.hyper`), and how the runs share a
    compiled call (`axis`: "map" or "vmap")."""

    seeds: tuple[int, ...]
    hyper: object
    axis: str = "map"

    @property
    def runs(self) -> int:
        return len(self.seeds)

    @staticmethod
    def of(method, cfg) -> RunSpec:
        """The runs of `msmar train`: seeds 0..cfg.seeds-1, all with cfg's hyper values."""
        one = method.hyper(cfg)
        hyper = jax.tree.map(lambda a: jnp.broadcast_to(a, (cfg.seeds,)), one)
        return RunSpec(tuple(range(cfg.seeds)), hyper, cfg.runs_axis)

    @staticmethod
    def of_configs(method, cfgs: list, seeds: list[int], axis: str = "map") -> RunSpec:
        """One run per (config, seed) pair: the configs differ in traced values only."""
        if len(cfgs) != len(seeds):
            raise ValueError(f"{len(cfgs)} configs for {len(seeds)} seeds")
        return RunSpec(tuple(int(s) for s in seeds), stack([method.hyper(c) for c in cfgs]), axis)

    def keys(self, stream: int) -> jax.Array:
        return seed_keys(self.seeds, stream)


def init(stage, cfg, spec: RunSpec):
    """The stage's runners [R] (one compiled call)."""
    return jax.jit(jax.vmap(functools.partial(stage.init, cfg)))(
        spec.keys(stage.stream), spec.hyper
    )


def chunk_fn(stage, cfg, learn: bool, axis: str):
    """Jitted `fn(runner [R], frozen [R], hyper [R], env_params) -> (runner, metrics [R])`:
    one chunk of every run (the runner is donated)."""
    one = stage.chunk(cfg, learn)
    return jax.jit(over_runs(one, (0, 0, 0, None), axis), donate_argnums=0)


def abstract_runner(stage, cfg, runs: int):
    """Shapes and dtypes of the stage's runners [R] (restore targets)."""
    one = jax.eval_shape(functools.partial(stage.init, cfg, jax.random.PRNGKey(0), None))
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct((runs, *a.shape), a.dtype), one)


def abstract_result(stage, cfg, runs: int):
    """Shapes and dtypes of the stage's result [R] (what `params/` holds for it)."""
    one = jax.eval_shape(lambda: stage.result(stage.init(cfg, jax.random.PRNGKey(0), None)))
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct((runs, *a.shape), a.dtype), one)
