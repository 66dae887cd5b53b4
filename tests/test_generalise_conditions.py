"""The generalisation table's conditions (`runs.generalise`): the default set covers every
evader and more obstacles than the curriculum's last level; a condition's EnvParams
overrides parse, validate as `envs.make_params` validates, and land after the level
(`envs.override_params` against `make_params` with the same values); a condition is
flagged where the switching agent crashes more than its pursuit policy (paired interval
above 0) or loses more than 10 points of success (hand-built rows)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import envs
from msmar_jax.runs import config, generalise

CFG = config.load("experiments/configs/msmar.toml", "quick", ())


def test_the_default_conditions_stress_what_training_did_not_show():
    labels = [c.label for c in generalise.CONDITIONS]
    for evader in envs.EVADERS:
        assert f"spheres_paper / {evader}" in labels
    last = envs.CURRICULUM[-1][0]
    crowded = [c for c in generalise.CONDITIONS if dict(c.env).get("n_obstacles", 0) > last]
    assert {c.scenario for c in crowded} == {"mixed", "cylinders", "dynamic"}
    assert "mixed level 3 / flee, n_obstacles=16" in labels
    generalise.check_conditions(CFG, generalise.CONDITIONS)  # every one is allowed


@pytest.mark.parametrize(("text", "want"), [
    ("mixed/flee", generalise.Condition("mixed", "flee")),
    ("mixed/flee/2", generalise.Condition("mixed", "flee", 2)),
    ("mixed/flee/3/n_obstacles=16/speed_scale=0.5",
     generalise.Condition("mixed", "flee", 3, (("n_obstacles", 16.0), ("speed_scale", 0.5)))),
    ("cylinders/advantage/v_max_evader=250",
     generalise.Condition("cylinders", "advantage", None, (("v_max_evader", 250.0),))),
])  # fmt: skip
def test_conditions_parse(text, want):
    assert generalise.parse_condition(text) == want


@pytest.mark.parametrize(("text", "needle"), [
    ("mixed", "must be SCENARIO/EVADER"),
    ("mixed/flee/x", "level 'x' must be an integer"),
    ("mixed/flee/n_obstacles=many", "n_obstacles='many' must be a number"),
    ("mixed/flee/n_obstacles=4/2", "only the part after EVADER may be a level"),
])  # fmt: skip
def test_bad_conditions_are_one_line_errors(text, needle):
    with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
        generalise.parse_condition(text)


@pytest.mark.parametrize(("text", "needle"), [
    ("mixed/flee/3/n_obstacles=17", "n_obstacles=17 must be an integer in [0, 16]"),
    ("spheres_paper/flee/n_obstacles=6", "n_obstacles=6 must be an integer in [0, 5]"),
    ("mixed/flee/n_obstacle=4", "unknown env parameter 'n_obstacle' (did you mean 'n_obstacles'?)"),
    ("mixed/flee/v_min=500", "v_min=500 must be <= v_max_evader"),
    ("mixed/fle", "evader 'fle' must be one of"),
])  # fmt: skip
def test_overrides_are_validated_before_any_evaluation(text, needle):
    with pytest.raises(ValueError) as info:
        generalise.check_conditions(CFG, [generalise.parse_condition(text)])
    assert needle in str(info.value) and str(info.value).startswith("--conditions ")


def test_overrides_land_after_the_level():
    env = CFG.eval_env("mixed", "flee")
    level = envs.curriculum_params(env.params, 3)
    got = envs.override_params(env.config, level, n_obstacles=16, d_safe=800.0)
    n, scale = envs.CURRICULUM[3]
    want = envs.make_params(env.config, n_obstacles=16, speed_scale=scale, d_safe=800.0)
    assert int(level.n_obstacles) == n
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype


def test_level_obstacles_train_a_level_as_crowded_as_a_condition():
    """`level_obstacles` sets each training level's obstacle count (the oracle: the params
    a generalisation condition builds for the same count); the default's last level holds
    16, the spec's ([]) envs.CURRICULUM's 12; stage 1 is shared, stages 2-3 are new
    trainings, and the spec's identities leave the key out (the trainings stored before
    it existed)."""
    from msmar_jax import methods
    from msmar_jax.methods.msmar import recovery
    from msmar_jax.runs import sweep_store

    spec = config.load("experiments/configs/msmar.toml", "quick", ["level_obstacles=[]"])
    assert CFG.level_obstacles == (2, 4, 8, 16)
    got = CFG.level_params(3)
    env = CFG.train_env()
    want = envs.override_params(env.config, envs.curriculum_params(env.params, 3), n_obstacles=16)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    assert int(spec.level_params(3).n_obstacles) == envs.CURRICULUM[3][0] == 12
    assert recovery.obstacle_slots(CFG) == 16 > recovery.obstacle_slots(spec) == 12
    msmar = methods.get("msmar")
    ids = [[sweep_store.identity(msmar, c, 0, i) for i in range(3)] for c in (CFG, spec)]
    assert ids[0][0] == ids[1][0] and ids[0][1] != ids[1][1] and ids[0][2] != ids[1][2]
    assert "level_obstacles" not in sweep_store.flat(spec)
    assert sweep_store.flat(CFG)["level_obstacles"] == (2, 4, 8, 16)
    # msmar_spec pins the spec's curriculum (its overlay): the former default's trainings
    spec_method = config.load("experiments/configs/msmar.toml", "quick", ["method=msmar_spec"])
    assert spec_method.level_obstacles == ()
    bad = {"[2, 4, 8]": "level_obstacles must be empty or hold 4 counts",
           "[2, 4, 8, 17]": "too few obstacle slots"}  # fmt: skip
    for value, needle in bad.items():
        sets = [f"level_obstacles={value}"]
        with pytest.raises(config.ConfigError, match=needle):
            config.load("experiments/configs/msmar.toml", "quick", sets)


def _row(crash, success):
    """A row whose paired differences are given (mean, lo, hi) per metric."""

    def m(mean, lo, hi):
        return {"mean": mean, "ci95": [lo, hi]}

    return {"d": {"crash_rate": m(*crash), "success_rate": m(*success)}}


@pytest.mark.parametrize(("crash", "success", "want"), [
    ((0.02, 0.005, 0.04), (0.0, -0.02, 0.02), ["crashes more (+0.020)"]),
    ((0.02, -0.001, 0.04), (0.0, -0.02, 0.02), []),  # interval reaches 0: not shown
    ((-0.1, -0.2, -0.05), (-0.15, -0.2, -0.1), ["success -0.150"]),
    ((-0.1, -0.2, -0.05), (-0.10, -0.2, -0.0), []),  # exactly 10 points: not more
    ((0.05, 0.01, 0.09), (-0.2, -0.3, -0.1), ["crashes more (+0.050)", "success -0.200"]),
])  # fmt: skip
def test_flags_mark_where_the_safety_layer_is_worse(crash, success, want):
    assert generalise.flags(_row(crash, success), "d") == want
