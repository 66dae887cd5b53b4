"""The shapes and scenarios of `msmar bench peers` (DESIGN.md §5).

- "small": 64 envs, actor and critic 128-128, batch 128, one update per env step (of all
  envs), the shapes that suit 2 CPU cores;
- "authors": 100 envs, actor and critic 512-256, batch 4096, one update per env step
  (the paper's GPU shapes).

Every peer trains DDPG on the same game (`envs.make(scenario, evader="flee")`) with
these shapes and the same learning rates, tau, gamma and exploration noise
(`ddpg.HyperConfig` defaults); the learners differ only where a library fixes a choice
(the notes in :mod:`.skrl_ddpg` and :mod:`.rejax_ddpg`).
"""

from __future__ import annotations

import dataclasses

SCENARIOS = ("pursuit", "spheres_paper")
OBSTACLE_SLOTS = {"pursuit": 0, "spheres_paper": 16}


@dataclasses.dataclass(frozen=True)
class Shape:
    name: str
    envs: int
    hidden: tuple[int, ...]
    batch: int
    updates_per_step: int = 1
    buffer: int = 200_000


SHAPES = {
    "small": Shape("small", envs=64, hidden=(128, 128), batch=128),
    "authors": Shape("authors", envs=100, hidden=(512, 256), batch=4096),
}


def make_env(scenario: str):
    """The benchmark's env: `scenario` against the flee evader; obstacle slots only where
    the scenario has obstacles (16, the training layout), so the pursuit observation is
    the 22 ego features."""
    import envs

    return envs.make(scenario, evader="flee", max_obstacles=OBSTACLE_SLOTS[scenario])


def update_flops(shape: Shape, obs: int, action: int = 3) -> float:
    """Multiply-add FLOPs of one DDPG update's dense layers (2 per multiply-add): the
    critic step (target actor and target critic forward, critic forward and backward:
    the backward is 2x a forward) and the actor step (actor and critic forward, the
    critic's input gradient (1x) and the actor's backward (2x)): the least work an update
    needs, the same count for every peer. Biases, activations and Adam are left out."""

    def mlp(sizes):
        return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))

    actor = mlp((obs, *shape.hidden, action))
    critic = mlp((obs + action, *shape.hidden, 1))
    critic_step = actor + critic + 3 * critic  # target pi', target Q', Q fwd + bwd (2x)
    actor_step = 3 * actor + 2 * critic  # pi, Q forward; dQ/da (1x), the actor's bwd (2x)
    return float(shape.batch * (critic_step + actor_step))
