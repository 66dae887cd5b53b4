"""The run axis (ARCHITECTURE.md rules 1-2): a run is (seed, traced hyper values); R runs
share every compiled call of a stage. Keys come from (seed, stage stream), never from a
run's position in the batch; with `axis = "map"` a run's numbers are bitwise those it
gets alone."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from msmar_jax.core.axis import over_runs


def seed_keys(seeds, stream: int) -> jax.Array:
    """Training keys [R] of one stage: fold_in(PRNGKey(seed), stream) for each seed."""
    seeds = jnp.asarray(seeds)
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), stream))(seeds)


def stack(trees: list):
    """One pytree with a leading run axis [R] from R pytrees of the same structure."""
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *trees)


RUNS = "runs"  # the mesh axis the runs are sharded over


def runs_mesh(devices: int | None = None) -> Mesh | None:
    """A 1-D mesh ("runs") over the first `devices` of jax.devices() (default all);
    None for one device (nothing to shard)."""
    have = jax.devices()
    n = len(have) if devices is None else devices
    if n > len(have):
        raise ValueError(
            f"--devices {n}: JAX sees {len(have)} device(s) ({have[0].platform}); "
            "on a CPU set XLA_FLAGS=--xla_force_host_platform_device_count=N"
        )
    return None if n == 1 else Mesh(np.asarray(have[:n]), (RUNS,))


def default_devices() -> int:
    """The devices runs are sharded over by default: every device JAX has (on a CPU the
    host devices msmar_jax asked for, one per core up to 2: msmar_jax.xla_setup)."""
    return len(jax.devices())


def platform() -> str:
    """The platform JAX runs on: "cpu", "gpu" or "tpu" (starts the backend)."""
    return jax.default_backend()


def padding(runs: int, devices: int) -> tuple[int, int]:
    """(devices used, padding runs) for `runs` runs on up to `devices` devices: never more
    devices than runs, and R + padding a multiple of the devices used."""
    used = max(1, min(devices, runs))
    return used, (-runs) % used


def pad_tree(tree, pad: int):
    """`tree` [R, ...] with its last run repeated `pad` times (host arrays stay NumPy)."""
    if not pad:
        return tree

    def grow(a):
        xp = np if isinstance(a, np.ndarray) else jnp
        return xp.concatenate([a, xp.repeat(a[-1:], pad, 0)])

    return jax.tree.map(grow, tree)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """R runs of one method and config group: their seeds and their traced hyper values
    [R] ({stage or policy part: values}, `Method.hyper`), and how the runs share a
    compiled call (`axis`: "map" or "vmap"). With a `mesh` the runs axis is sharded over
    its devices (`NamedSharding(mesh, P("runs"))`), each device running its own runs;
    the last `pad` runs are copies that only make R a multiple of the device count
    (`real` drops them before anything is reported)."""

    seeds: tuple[int, ...]
    hyper: object
    axis: str = "map"
    mesh: Mesh | None = None
    pad: int = 0

    @property
    def runs(self) -> int:
        return len(self.seeds)

    @property
    def devices(self) -> int:
        """How many devices the runs are sharded over (1: not sharded)."""
        return 1 if self.mesh is None else self.mesh.devices.size

    def sharding(self) -> NamedSharding | None:
        return None if self.mesh is None else NamedSharding(self.mesh, P(RUNS))

    def place(self, tree):
        """`tree` [R, ...] on the mesh (sharded over runs), or unchanged without one."""
        where = self.sharding()
        return tree if where is None else jax.device_put(tree, where)

    def real(self, tree):
        """`tree` [R, ...] without the padding runs."""
        n = self.runs - self.pad
        return tree if not self.pad else jax.tree.map(lambda a: a[:n], tree)

    def unpadded(self) -> RunSpec:
        """The real runs alone, on one device."""
        n = self.runs - self.pad
        return RunSpec(self.seeds[:n], self.real(self.hyper), self.axis)

    def on_devices(self, devices: int) -> RunSpec:
        """These (real) runs sharded over up to `devices` devices: the last run repeated
        until the count divides (`padding`); a padding run computes exactly what the run
        it copies does (keys come from the seed), and `real` drops it."""
        base = self.unpadded()
        used, pad = padding(base.runs, devices)
        if used == 1:
            return base
        return RunSpec(base.seeds + base.seeds[-1:] * pad, pad_tree(base.hyper, pad),
                       self.axis, runs_mesh(used), pad)  # fmt: skip

    @staticmethod
    def of(method, cfg, devices: int = 1) -> RunSpec:
        """The runs of `msmar train`: seeds 0..cfg.seeds-1, all with cfg's hyper values,
        sharded over up to `devices` devices (a Trainer's default: `default_devices()`)."""
        one = method.hyper(cfg)
        hyper = jax.tree.map(lambda a: jnp.broadcast_to(a, (cfg.seeds,)), one)
        runs = RunSpec(tuple(range(cfg.seeds)), hyper, cfg.runs_axis)
        return runs.on_devices(devices)

    @staticmethod
    def of_configs(method, cfgs: list, seeds: list[int], axis: str = "map",
                   upto: int | None = None) -> RunSpec:  # fmt: skip
        """One run per (config, seed) pair: the configs differ in traced values only
        (`upto`: the hyper values of the stages up to that index, `Method.hyper`)."""
        if len(cfgs) != len(seeds):
            raise ValueError(f"{len(cfgs)} configs for {len(seeds)} seeds")
        hyper = stack([method.hyper(c, upto) for c in cfgs])
        return RunSpec(tuple(int(s) for s in seeds), hyper, axis)

    def keys(self, stream: int) -> jax.Array:
        return seed_keys(self.seeds, stream)

    def with_hyper(self, hyper) -> RunSpec:
        return dataclasses.replace(self, hyper=hyper)


def init(stage, cfg, spec: RunSpec):
    """The stage's runners [R] (one compiled call; placed on the runs mesh). A config with
    an LSTM/RNN encoder initialises one run after another (`lax.map`): a vmapped init of
    those encoders (flax `nn.scan`) never finishes on XLA:CPU (jax 0.10.2: it waits
    forever with every thread idle); every other config keeps the vmapped init."""
    one = functools.partial(stage.init, cfg)
    if _recurrent(cfg):
        fn = jax.jit(lambda keys, hyper: jax.lax.map(lambda a: one(*a), (keys, hyper)))
    else:
        fn = jax.jit(jax.vmap(one))
    runners = fn(spec.keys(stage.stream), spec.hyper)
    return spec.place(runners)


def _recurrent(cfg) -> bool:
    """Whether any learner of the config has a recurrent obstacle encoder."""
    found = []

    def walk(obj):
        if dataclasses.is_dataclass(obj):
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                if f.name == "encoder" and v in ("lstm", "rnn"):
                    found.append(f.name)
                elif dataclasses.is_dataclass(v):
                    walk(v)

    walk(cfg)
    return bool(found)


def chunk_fn(stage, cfg, learn: bool, axis: str, mesh: Mesh | None = None):
    """Jitted `fn(runner [R], frozen [R], hyper [R], env_params) -> (runner, metrics [R])`:
    one chunk of every run (the runner is donated). With a mesh: `PerDevice`, each
    device running its own block of runs."""
    fn = jax.jit(over_runs(stage.chunk(cfg, learn), (0, 0, 0, None), axis), donate_argnums=0)
    return fn if mesh is None else PerDevice(fn, mesh)


class PerDevice:
    """A jitted function of arrays [R, ...] run on a 1-D "runs" mesh: the arguments are
    laid out as `NamedSharding(mesh, P("runs"))` (the last argument, env params, is
    replicated), each device runs the same jitted program on its own block of runs
    (dispatched asynchronously, so the devices run at once) and the outputs are the
    blocks joined, without a copy, into arrays with that sharding again. Runs are
    independent, so nothing is communicated, and each block's numbers are bitwise those
    of the same runs on one device (`shard_map` was 1 ulp off in the discriminator's
    rollouts on this CPU: XLA compiles its partitioned body differently). The price: one
    compile per device. A call returns when every device's block is done."""

    def __init__(self, jitted, mesh: Mesh):
        self.jitted, self.mesh = jitted, mesh
        self.devices = list(mesh.devices.flat)
        self.sharding = NamedSharding(mesh, P(RUNS))
        self.compiled: list | None = None

    def _blocks(self, args) -> list[tuple]:
        *runs, shared = args
        runs = jax.device_put(runs, self.sharding)
        per = []
        for dev in self.devices:
            local = jax.tree.map(
                lambda a, d=dev: next(s.data for s in a.addressable_shards if s.device == d), runs
            )
            per.append((*local, jax.device_put(shared, dev)))
        return per

    def lower(self, *args):
        """Compile for every device (`fn.lower(*args).compile()`, as for a jit)."""
        self.compiled = [self.jitted.lower(*b).compile() for b in self._blocks(args)]
        return self

    def compile(self):
        return self

    def __call__(self, *args):
        blocks = self._blocks(args)
        if self.compiled is None:
            self.lower(*args)
        outs = [c(*b) for c, b in zip(self.compiled, blocks, strict=True)]
        # Every device's block done before anything reads the joined arrays. Seen without
        # it (a 48,000-step discriminator fit on 2 host devices, 2 cores): the report's
        # program over both devices reached its all-reduce on device 0 while device 1
        # still ran its block, and XLA:CPU's rendezvous aborted the process after 40 s
        # (likely: the waiting part holds one of the pool's 2 threads, which the busy
        # device's split matmul needs).
        jax.block_until_ready(outs)
        return jax.tree.map(self._join, *outs)

    def _join(self, *blocks):
        shape = (sum(b.shape[0] for b in blocks), *blocks[0].shape[1:])
        return jax.make_array_from_single_device_arrays(shape, self.sharding, list(blocks))


def abstract_runner(stage, cfg, runs: int, sharding=None):
    """Shapes and dtypes of the stage's runners [R] (restore targets, with the runs'
    sharding when they are sharded)."""
    one = jax.eval_shape(functools.partial(stage.init, cfg, jax.random.PRNGKey(0), None))
    return jax.tree.map(
        lambda a: jax.ShapeDtypeStruct((runs, *a.shape), a.dtype, sharding=sharding), one
    )


def abstract_result(stage, cfg, runs: int):
    """Shapes and dtypes of the stage's result [R] (what `params/` holds for it)."""
    one = jax.eval_shape(lambda: stage.result(stage.init(cfg, jax.random.PRNGKey(0), None)))
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct((runs, *a.shape), a.dtype), one)
