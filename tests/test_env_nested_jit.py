"""The env's nested-jit helpers (`envs.dynamics.sin_cos`, `arccos`, the threefry hash in
`envs.prng`) exist to cut tracing time only (docs/performance.md 5.6): XLA inlines the
calls, so a reset and a step must be bitwise what their plain bodies give. The oracle is
the same program with every helper replaced by its unjitted body."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import core, dynamics, evader, observation, obstacles, prng

JITTED = (dynamics.sin_cos, dynamics.arccos, prng._threefry2x32)
MODULES = (dynamics, obstacles, core, evader, observation, prng)


def _episode(cfg, params):
    def one(key):
        gs = envs.reset(cfg, params, key)
        a = jax.random.uniform(jax.random.fold_in(key, 1), (4, 3), jnp.float32, -1.0, 1.0)

        def body(gs, act):
            gs, obs, reward, info = envs.step(cfg, params, gs, act)
            return gs, (obs, reward, info.terminated)

        return jax.lax.scan(body, gs, a)[1]

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(3), 64))


@pytest.mark.slow  # ~40 s; make test keeps the end-to-end proof: the tiny run's bitwise
# record (test_train_cli), made before these helpers were jitted, still matches
def test_nested_jit_helpers_give_the_plain_bodies_bits(monkeypatch):
    cfg = envs.EnvConfig(scenario="mixed", evader="advantage")
    params = envs.curriculum_params(envs.make_params(cfg), 3)
    jitted = _episode(cfg, params)
    for module in MODULES:
        for name, value in vars(module).copy().items():
            if any(value is f for f in JITTED):
                monkeypatch.setattr(module, name, value.__wrapped__)
    assert all(not any(v is f for f in JITTED) for m in MODULES for v in vars(m).values())
    plain = _episode(cfg, params)
    for a, b in zip(jax.tree.leaves(jitted), jax.tree.leaves(plain), strict=True):
        np.testing.assert_array_equal(a, b)
