"""Stage 1 of MSMAR: the DDPG pursuit policy in the obstacle-free `pursuit` scenario
(DESIGN.md §3.5), chunks of the generic rollout (`core.rollout`)."""

from __future__ import annotations

import dataclasses
import functools

from envs import reference
from msmar_jax.core import ddpg, rollout
from msmar_jax.methods.base import Block


def act(spec: rollout.Step, runner: rollout.Runner, frozen, hyper, env_params, key):
    """Learning: the actor's action with exploration noise; warm-up: the demonstrator's
    (scripted lead pursuit) or uniform random actions."""
    h = hyper["pursuit"]
    if spec.learn:
        actor, _ = spec.options
        action = actor.apply(runner.learner.actor_params, runner.env_state.obs)
        action = ddpg.explore(key, action, h.noise_std)
    else:
        _, demo = spec.options
        action = rollout.warmup_actions(spec.env, env_params, runner.env_state, key,
                                        h.noise_std, demo)  # fmt: skip
    return action, None, {}


def make_transition(spec, hyper, env_params, state, action, stepped):
    return rollout.transition(state.obs, action, stepped)


def learner_hyper(hyper):
    return hyper["pursuit"], None


@dataclasses.dataclass(frozen=True)
class PursuitStage(rollout.DDPGStage):
    """Stage 1: DDPG pursuit against `pursuit_evader`, warm-up chunks then learning."""

    name: str = "pursuit"
    stream: int = 1
    keys: tuple[str, ...] = (
        "seeds", "runs_axis", "chunk_steps", "pursuit_evader", "pursuit", "pursuit_hyper",
        "pursuit_warmup_chunks", "pursuit_demo", "pursuit_chunks",
    )  # fmt: skip
    reads: tuple[str, ...] = ()
    summary_key: str | None = None
    traced: tuple[str, ...] = ("pursuit_hyper",)

    def blocks(self, cfg) -> list[Block]:
        return [Block(False, cfg.pursuit_warmup_chunks), Block(True, cfg.pursuit_chunks)]

    def hyper(self, cfg) -> ddpg.Hyper:
        return cfg.pursuit_hyper.make()

    def init(self, cfg, key, hyper) -> rollout.Runner:
        env = cfg.pursuit_env()
        return rollout.init_runner(key, env, cfg.pursuit, env.params)

    def chunk(self, cfg, learn: bool):
        demo = reference.lead_pursuit if cfg.pursuit_demo == "lead" else None
        spec = rollout.Step(cfg.pursuit_env(), cfg.pursuit, learn, act, make_transition,
                            learner_hyper, options=(cfg.pursuit.actor(), demo))  # fmt: skip
        return functools.partial(rollout.chunk, spec, cfg.chunk_steps)

    def env_params(self, cfg, level):
        return cfg.pursuit_env().params

    def ddpg_config(self, cfg) -> ddpg.DDPGConfig:
        return cfg.pursuit
