"""A key a stage declares traced (`Stage.traced`) must reach its compiled chunk only as
an array of `hyper(cfg)`: the sweep leaves traced keys out of a group's signature
(`sweep_store.signature`) and runs with other values share one compiled call, so a traced
key read as a Python value would give every run of the group the first run's value,
silently. Oracle: the chunk's program (its jaxpr, with every input abstract) must be
the same for two configs that differ only in one traced key, while `hyper(cfg)` holds
the new value. One trace per stage class and key (the stage's and the policies'
traced keys) on the tiny config."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import pytest
from test_train_cli import TINY

from msmar_jax import methods
from msmar_jax.runs import config, sweep_store

# the tiny config with every optional traced term on, so that its weight is checked too
ON = ("pursuit_bc_weight=0.4", "recovery.bc_weight=0.4", "recovery.closing_weight=0.5",
      "recovery.danger_weight=0.5", "recovery.capture_bonus=20")  # fmt: skip


def _cfg(method: str, sets=()):
    import tomllib

    data = tomllib.loads(TINY)
    return config.resolve(data, "tiny.toml", None, (f"method={method}", *ON, *sets))


def _abstract(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), tree)


def _program(method, cfg, stage) -> str:
    """The jaxpr of one learning chunk of one run, every input abstract."""
    key = jax.random.PRNGKey(0)
    hyper = method.hyper(cfg)  # every stage's and policy's, as the trainer passes it
    runner = jax.eval_shape(functools.partial(stage.init, cfg, key, hyper))
    frozen = {
        s.name: jax.eval_shape(lambda s=s: s.result(s.init(cfg, key, None)))
        for s in method.stages
        if s.name in stage.reads
    }
    level = cfg.levels[-1] if hasattr(cfg, "levels") else None
    params = _abstract(stage.env_params(cfg, level))
    return str(jax.make_jaxpr(stage.chunk(cfg, True))(runner, frozen, _abstract(hyper), params))


def _is_table(cfg, key: str) -> bool:
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return dataclasses.is_dataclass(obj)


def _other(value: float) -> float:
    """A different valid value of a traced float (zero stays the 'off' of a static fact)."""
    return value * 0.5 if value != 0 else value


SLOW = pytest.mark.slow  # about 2 minutes of traces in all; make test-slow
# every stage class once: msmar's three, and the baselines' shared stage in both variants.
# make test checks the recovery stage's own scalar keys and the switch's epsilon (the
# hand-declared ones); make test-slow every traced key of every stage, tables included.
CASES = [
    ("msmar", 2, False),
    pytest.param("msmar", 0, True, marks=SLOW),
    pytest.param("msmar", 1, True, marks=SLOW),
    pytest.param("msmar", 2, True, marks=SLOW),
    pytest.param("negative_reward", 1, True, marks=SLOW),
    pytest.param("primal_dual", 1, True, marks=SLOW),
]


@pytest.mark.parametrize(("name", "index", "tables"), CASES)
def test_a_traced_key_never_enters_the_compiled_program(name, index, tables):
    method = methods.get(name)
    stage = method.stages[index]
    cfg = _cfg(name)
    declared = (*stage.traced, *method.policy_traced)
    if not tables:  # the scalar keys only, not the learners' hyper tables
        declared = tuple(t for t in declared if not _is_table(cfg, t))
    keys = [
        k for k, v in sweep_store.flat(cfg).items()
        if sweep_store._under(k, declared) and isinstance(v, float) and _other(v) != v
    ]  # fmt: skip
    assert keys, f"{name}/{stage.name} declares no traced float to check"
    base = _program(method, cfg, stage)
    for key in keys:
        value = sweep_store.flat(cfg)[key]
        other = _cfg(name, (f"{key}={_other(value)!r}",))
        assert stage.static(other) == stage.static(cfg), key
        leaves = jax.tree.leaves(method.hyper(other))
        assert any(np.isclose(np.asarray(x), _other(value)).any() for x in leaves), (
            f"{key}: hyper(cfg) does not carry the value"
        )
        assert _program(method, other, stage) == base, (
            f"{name}/{stage.name}: {key} is declared traced but its value is compiled in"
        )
