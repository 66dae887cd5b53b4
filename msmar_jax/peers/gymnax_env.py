"""The game in the gymnax form rejax 0.1.3 steps: ``reset(key, params) -> (obs, state)``
and ``step(key, state, action, params) -> (obs, state, reward, done, info)``, one env,
auto-reset inside the step (the 5-tuple of the gymnax rejax was written for; gymnax
1.x's `Environment.step` returns 6 values, which rejax 0.1.3 cannot unpack, so this
adapter does not inherit it).

A done env continues from a fresh start drawn from its own key (`envs.auto_reset_step`,
the reset ours uses), so the step's `key` is not needed; `done` is terminated or
truncated (rejax does not bootstrap through either). The spaces are gymnax `Box`es,
imported only when asked for (gymnax is a peer dependency).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Params:
    max_steps_in_episode: int = 50


class GymnaxPursuit:
    """`env` (an `envs.PursuitEnv`) as a gymnax-style env."""

    def __init__(self, env):
        self.env = env
        self.default_params = Params(int(env.params.max_steps))

    @property
    def name(self) -> str:
        return f"msmar_{self.env.config.scenario}"

    def reset(self, key, params=None):
        state = self.env.reset(key)
        return state.obs, state

    def step(self, key, state, action, params=None):
        import envs

        cont, stepped = envs.auto_reset_step(self.env, state, action)
        info = {"terminated": stepped.info["terminated"], "truncated": stepped.info["truncated"]}
        return cont.obs, cont, stepped.reward, stepped.done > 0, info

    def action_space(self, params=None):
        from gymnax.environments import spaces

        return spaces.Box(low=-1.0, high=1.0, shape=(3,), dtype=jnp.float32)

    def observation_space(self, params=None):
        from gymnax.environments import spaces

        return spaces.Box(low=-jnp.inf, high=jnp.inf, shape=(self.env.observation_size,),
                          dtype=jnp.float32)  # fmt: skip
