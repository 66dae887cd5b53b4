"""skrl's PyTorch DDPG (the authors' stack) on the game, timed as `msmar bench peers`
runs it.

The learner is skrl's own `DDPG` agent, `RandomMemory` and `SequentialTrainer`, as a
skrl user writes them: ReLU MLPs with a tanh actor (the shape's widths), Q(s, a) on the
concatenation, Adam (actor 3e-4, critic 1e-3), polyak 0.005, gamma 0.99, Gaussian
exploration noise 0.2, global-norm clipping 1.0, `gradient_steps` = the shape's updates
per env step, the replay 200k transitions over the envs, learning from the first step
whose replay holds a batch. The env is :func:`vector_env.vector_env` through skrl's
gymnasium wrapper, on the faster backend for skrl (the bench measures both; the JAX
env is ~5x the NumPy reference at 64-100 envs here). Checkpoints and TensorBoard
writes are off (they are I/O, not learning).

Several seeds run the way a skrl user runs them: one process per seed, all at once,
each with `torch.set_num_threads(threads)`; :func:`many` starts them, lets each build
and warm up, then times them together from a barrier.
"""

from __future__ import annotations

import multiprocessing as mp
import time

from msmar_jax.peers.shapes import Shape, make_env


def _models(obs_space, act_space, hidden, device):
    import torch
    from skrl.models.torch import DeterministicMixin, Model
    from torch import nn

    def mlp(n_in, n_out, out=None):
        layers, last = [], n_in
        for h in hidden:
            layers += [nn.Linear(last, h), nn.ReLU()]
            last = h
        layers.append(nn.Linear(last, n_out))
        if out is not None:
            layers.append(out)
        return nn.Sequential(*layers)

    class Actor(DeterministicMixin, Model):
        def __init__(self):
            Model.__init__(self, observation_space=obs_space, action_space=act_space,
                           device=device)  # fmt: skip
            DeterministicMixin.__init__(self, clip_actions=False)
            self.net = mlp(self.num_observations, self.num_actions, nn.Tanh())

        def compute(self, inputs, role=""):
            return self.net(inputs["observations"]), {}

    class Critic(DeterministicMixin, Model):
        def __init__(self):
            Model.__init__(self, observation_space=obs_space, action_space=act_space,
                           device=device)  # fmt: skip
            DeterministicMixin.__init__(self, clip_actions=False)
            self.net = mlp(self.num_observations + self.num_actions, 1)

        def compute(self, inputs, role=""):
            x = torch.cat([inputs["observations"], inputs["taken_actions"]], dim=-1)
            return self.net(x), {}

    return {"policy": Actor(), "target_policy": Actor(), "critic": Critic(),
            "target_critic": Critic()}  # fmt: skip


def build(shape: Shape, scenario: str, backend: str, seed: int, timesteps: int):
    """(trainer, the wrapped vector env) for `timesteps` vector steps."""
    import torch
    from skrl.agents.torch.ddpg import DDPG
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.memories.torch import RandomMemory
    from skrl.resources.noises.torch import GaussianNoise
    from skrl.trainers.torch import SequentialTrainer
    from skrl.utils import set_seed

    from msmar_jax.peers import vector_env

    set_seed(seed)
    raw = vector_env.vector_env(vector_env.make_batch(backend, make_env(scenario), shape.envs))
    env = wrap_env(raw, wrapper="gymnasium", verbose=False)
    device = torch.device("cpu")
    memory = RandomMemory(memory_size=shape.buffer // shape.envs, num_envs=shape.envs,
                          device=device)  # fmt: skip
    models = _models(env.observation_space, env.action_space, shape.hidden, device)
    cfg = {
        "gradient_steps": shape.updates_per_step, "batch_size": shape.batch,
        "discount_factor": 0.99, "polyak": 0.005, "learning_rate": (3e-4, 1e-3),
        "learning_starts": -(-shape.batch // shape.envs), "grad_norm_clip": 1.0,
        "exploration_noise": GaussianNoise, "exploration_noise_kwargs": {"mean": 0.0, "std": 0.2},
        "experiment": {"write_interval": 0, "checkpoint_interval": 0},
    }  # fmt: skip
    agent = DDPG(models=models, memory=memory, observation_space=env.observation_space,
                 action_space=env.action_space, device=device, cfg=cfg)  # fmt: skip
    trainer = SequentialTrainer(env=env, agents=agent, cfg={
        "timesteps": timesteps, "headless": True, "disable_progressbar": True,
        "close_environment_at_exit": False,
    })  # fmt: skip
    return trainer, raw


def cell(shape: Shape, scenario: str, backend: str, warmup: int, steps: int, seed: int = 0,
         threads: int = 2, barrier=None) -> dict:  # fmt: skip
    """Train `warmup + steps` vector steps; time the last `steps` (from the start of env
    step call `warmup`, so learning has begun) to the end of the training."""
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    trainer, raw = build(shape, scenario, backend, seed, warmup + steps)
    raw.batch.reset(seed)  # compile the JAX env's step before anything is timed
    raw.batch.step(np.zeros((shape.envs, 3), np.float32))
    if barrier is not None:  # build everything first, then train together
        barrier.wait()
    start = time.perf_counter()
    trainer.train()
    end = time.perf_counter()
    t0 = raw.marks[warmup]
    return {
        "env_steps": steps * shape.envs,
        "updates": steps * shape.updates_per_step,
        "wall_s": end - t0,
        "start": start,
        "t0": t0,
        "end": end,
        "env_backend": backend,
        "threads": threads,
        "torch": torch.__version__,
    }


def _child(args, queue):
    try:
        queue.put(cell(*args))
    except BaseException as e:  # noqa: BLE001 - reported to the parent
        queue.put({"error": f"{type(e).__name__}: {e}"})


def many(shape: Shape, scenario: str, backend: str, warmup: int, steps: int, seeds: int,
         threads: int = 1) -> dict:  # fmt: skip
    """`seeds` skrl processes at once (spawned, `threads` torch threads each), released
    together from a barrier once all are built; the group's wall time runs from the
    first process's timed start to the last one's end."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(seeds), ctx.Queue()
    procs = [ctx.Process(target=_child, args=((shape, scenario, backend, warmup, steps, s,
                                               threads, barrier), queue))
             for s in range(seeds)]  # fmt: skip
    for p in procs:
        p.start()
    out = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    errors = [o["error"] for o in out if "error" in o]
    if errors:
        raise RuntimeError(f"skrl seed process failed: {errors[0]}")
    t0, end = min(o["t0"] for o in out), max(o["end"] for o in out)
    return {
        "env_steps": sum(o["env_steps"] for o in out), "updates": sum(o["updates"] for o in out),
        "wall_s": end - t0, "env_backend": backend, "threads": threads,
        "torch": out[0]["torch"], "processes": seeds,
    }  # fmt: skip
