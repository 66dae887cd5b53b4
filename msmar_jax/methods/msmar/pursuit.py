"""Stage 1 of MSMAR: the DDPG pursuit policy in the obstacle-free `pursuit` scenario
(docs/method.md 3.5), chunks of the generic rollout (`core.rollout`).

Departure from docs/method.md 3.5 when `pursuit_bc_weight` > 0 (the default): the actor loss
adds TD3+BC's behaviour-cloning term toward the scripted lead pursuit's action at each
stored state (`ddpg.actor_loss`), so that no seed's policy drifts into a pursuit that
never catches the evader; 0 is the spec's DDPG loss. The demonstrator is queried in
training only; the learned actor acts alone at test time."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from envs import reference
from msmar_jax.core import ddpg, rollout, traced
from msmar_jax.methods.base import STREAMS, Block


@struct.dataclass
class PursuitHyper:
    """Stage 1's traced values: its DDPG learner's and the behaviour-cloning weight (None
    where no demonstrator's actions are stored: the term does not exist)."""

    ddpg: ddpg.Hyper = traced.field("pursuit_hyper")
    bc_weight: jax.Array | None = traced.field("pursuit_bc_weight", gate="pursuit_uses_bc",
                                               default=None)  # fmt: skip

    @staticmethod
    def of(cfg) -> PursuitHyper:
        return traced.build(PursuitHyper, cfg)


@dataclasses.dataclass(frozen=True)
class Options:
    """Static parts of a stage-1 step: the actor network, the warm-up demonstrator and
    the demonstrator whose actions the bc term clones (None when unused)."""

    actor: object
    demo: object = None
    bc: object = None


def act(spec: rollout.Step, runner: rollout.Runner, frozen, hyper, env_params, key):
    """Learning: the actor's action with exploration noise; warm-up: the demonstrator's
    (scripted lead pursuit) or uniform random actions."""
    h = hyper["pursuit"].ddpg
    if spec.learn:
        action = spec.options.actor.apply(runner.learner.actor_params, runner.env_state.obs)
        action = ddpg.explore(key, action, h.noise_std)
    else:
        action = rollout.warmup_actions(spec.env, env_params, runner.env_state, key,
                                        h.noise_std, spec.options.demo)  # fmt: skip
    return action, None, {}


def demo_actions(spec: rollout.Step, env_params, state):
    """The bc demonstrator's actions [E, 3] at the envs' states (None without bc)."""
    if spec.options.bc is None:
        return None
    return jax.vmap(functools.partial(spec.options.bc, spec.env.config, env_params))(
        state.pipeline_state
    )


def make_transition(spec, hyper, env_params, state, action, stepped, store=None):
    t = rollout.transition(state.obs, action, stepped)
    return t.replace(demo_action=demo_actions(spec, env_params, state))


def learner_hyper(hyper):
    h = hyper["pursuit"]
    return h.ddpg, h.bc_weight


@dataclasses.dataclass(frozen=True)
class PursuitStage(rollout.DDPGStage):
    """Stage 1: DDPG pursuit against `pursuit_evader`, warm-up chunks then learning."""

    name: str = "pursuit"
    stream: int = STREAMS["pursuit"]
    keys: tuple[str, ...] = (
        "seeds", "runs_axis", "chunk_steps", "pursuit_evader", "pursuit", "pursuit_hyper",
        "pursuit_warmup_chunks", "pursuit_demo", "pursuit_chunks", "pursuit_bc_weight",
    )  # fmt: skip
    ignores: tuple[str, ...] = ()
    reads: tuple[str, ...] = ()
    summary_key: str | None = None
    progress: tuple[str, ...] = ("success", "crash", "critic_loss")

    @property
    def traced(self) -> tuple[str, ...]:
        return traced.sources(PursuitHyper)

    def static(self, cfg) -> tuple:
        """Whether the behaviour-cloning term exists is static (its weight is traced)."""
        return traced.gates(PursuitHyper, cfg)

    def blocks(self, cfg) -> list[Block]:
        return [Block(False, cfg.pursuit_warmup_chunks), Block(True, cfg.pursuit_chunks)]

    def hyper(self, cfg) -> PursuitHyper:
        return PursuitHyper.of(cfg)

    def init(self, cfg, key, hyper) -> rollout.Runner:
        env = cfg.pursuit_env()
        init = None
        if cfg.pursuit_bc_weight > 0.0:  # the replay stores the demonstrator's actions

            def init(state, action, stepped):
                t = rollout.transition(state.obs, action, stepped)
                return t.replace(demo_action=jnp.zeros((3,)))

        return rollout.init_runner(key, env, cfg.pursuit, env.params, init)

    def chunk(self, cfg, learn: bool):
        demo = reference.lead_pursuit if cfg.pursuit_demo == "lead" else None
        bc = reference.lead_pursuit if cfg.pursuit_bc_weight > 0.0 else None
        options = Options(cfg.pursuit.actor(), demo, bc)
        spec = rollout.Step(cfg.pursuit_env(), cfg.pursuit, learn, act, make_transition,
                            learner_hyper, options=options)  # fmt: skip
        return functools.partial(rollout.chunk, spec, cfg.chunk_steps)

    def env_params(self, cfg, level):
        return cfg.pursuit_env().params

    def ddpg_config(self, cfg) -> ddpg.DDPGConfig:
        return cfg.pursuit
