"""Pure-JAX UAV pursuit-evasion environment (docs/environment.md). Imports jax, brax, chex and
flax only; never msmar_jax.

    env = envs.make("spheres_paper", evader="flee")
    state = env.reset(jax.random.PRNGKey(0))
    state = env.step(state, jnp.zeros(3))
"""

from envs.brax_env import (
    FreshAutoResetWrapper,
    PursuitEnv,
    auto_reset_step,
    batch_auto_reset_step,
    make,
)
from envs.core import GameState, StepInfo, failure_margin, reset, step, target_margin
from envs.observation import EGO_SIZE, OBSTACLE_FEATURES, observation_size, split_observation
from envs.params import (
    CURRICULUM,
    EVADER_MIX,
    EVADERS,
    SCENARIOS,
    EnvConfig,
    EnvParams,
    curriculum_params,
    make_params,
    override_params,
    stack_params,
)

__all__ = [
    "CURRICULUM", "EGO_SIZE", "EVADER_MIX", "EVADERS", "OBSTACLE_FEATURES", "SCENARIOS",
    "EnvConfig", "EnvParams", "FreshAutoResetWrapper", "GameState", "PursuitEnv", "StepInfo",
    "auto_reset_step", "batch_auto_reset_step", "curriculum_params", "failure_margin", "make",
    "make_params", "observation_size", "override_params", "reset", "split_observation",
    "stack_params", "step", "target_margin",
]  # fmt: skip
