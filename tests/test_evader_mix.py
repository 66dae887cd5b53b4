"""`evader = "mix"` (docs/environment.md 2.2): each episode draws its evader kind at reset
from a stream of its own, and then acts bitwise as the env of that kind alone (the
oracle: the single-kind envs, each checked against the NumPy reference elsewhere)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import envs

EPISODES = 64


def _starts(env, n):
    return jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), n))


@pytest.mark.parametrize("scenario", ["mixed", "spheres_paper"])
def test_an_episode_of_the_mix_acts_as_its_kind_alone(scenario):
    mix = envs.make(scenario, evader="mix")
    starts = _starts(mix, EPISODES)
    kinds = np.asarray(starts.pipeline_state.evader_kind)
    assert set(kinds.tolist()) == set(range(len(envs.EVADER_MIX)))  # every kind drawn
    actions = jax.random.uniform(jax.random.PRNGKey(5), (12, EPISODES, 3), minval=-1, maxval=1)

    def roll(env, state):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.obs, s.reward, s.pipeline_state.evader_index)

        return jax.lax.scan(body, state, actions)[1]

    got = roll(mix, starts)
    for k, name in enumerate(envs.EVADER_MIX):
        alone = envs.make(scenario, evader=name)
        # the same start without the kind: every other draw of the reset is the mix's
        state = _starts(alone, EPISODES)
        same = jax.tree.map(np.asarray, state.pipeline_state.replace(evader_kind=None))
        for a, b in zip(jax.tree.leaves(same),
                        jax.tree.leaves(starts.pipeline_state.replace(evader_kind=None)),
                        strict=True):  # fmt: skip
            np.testing.assert_array_equal(a, np.asarray(b))
        want = roll(alone, state)
        rows = kinds == k
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(g)[:, rows], np.asarray(w)[:, rows])


def test_the_kinds_are_drawn_uniformly_and_redrawn_at_each_reset():
    mix = envs.make("mixed", evader="mix")
    kinds = np.asarray(_starts(mix, 4000).pipeline_state.evader_kind)
    counts = np.bincount(kinds, minlength=len(envs.EVADER_MIX))
    assert stats.chisquare(counts).pvalue > 1e-3, counts
    # a fresh start after an episode ends draws its kind again (auto-reset from the
    # env's own key): over many restarts every kind comes back
    state = _starts(mix, 8)
    seen = set()
    for i in range(20):
        state = state.replace(pipeline_state=state.pipeline_state.replace(
            key=jax.vmap(jax.random.fold_in, (0, None))(state.pipeline_state.key, i)))  # fmt: skip
        done = state.replace(done=jnp.ones(8))
        fresh = envs.brax_env._restart_done(mix, done, None)
        seen |= set(np.asarray(fresh.pipeline_state.evader_kind).tolist())
    assert seen == set(range(len(envs.EVADER_MIX)))


def test_weighted_kinds_are_the_numpy_intervals_of_the_same_draw():
    from envs import prng

    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    # the oracle: the reset's own uniform draw, placed in the weights' cumulative intervals
    u = np.asarray(jax.vmap(lambda k: prng.uniform(k, 1, 4)[0])(keys), np.float64)
    for w in ((0.7, 0.1, 0.1, 0.1), (0.0, 3.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0)):
        mix = envs.make("mixed", evader="mix", mix_weights=w)
        kinds = np.asarray(jax.vmap(mix.reset)(keys).pipeline_state.evader_kind)
        edges = np.cumsum(w)[:-1] / sum(w)
        np.testing.assert_array_equal(kinds, np.searchsorted(edges, u, side="right"))
        assert set(kinds.tolist()) == {k for k in range(4) if w[k] > 0}
    # equal weights draw exactly the unweighted mix's kinds
    uniform = np.asarray(_starts(envs.make("mixed", evader="mix", mix_weights=(2.0,) * 4),
                                 4000).pipeline_state.evader_kind)  # fmt: skip
    np.testing.assert_array_equal(uniform, _starts(envs.make("mixed", evader="mix"), 4000)
                                  .pipeline_state.evader_kind)  # fmt: skip
    with pytest.raises(ValueError, match="mix_weights=.*needs evader='mix'"):
        envs.make("mixed", evader="flee", mix_weights=(1.0, 1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="mix_weights=.*4 finite weights >= 0"):
        envs.make("mixed", evader="mix", mix_weights=(1.0, -1.0, 1.0, 1.0))


def test_only_the_mix_carries_a_kind_and_circle_stays_unseen():
    flee = envs.make("mixed", evader="flee").reset(jax.random.PRNGKey(0))
    assert flee.pipeline_state.evader_kind is None
    assert "circle" in envs.EVADERS and "circle" not in envs.EVADER_MIX
    with pytest.raises(ValueError, match="evader='mixx' is not one of .*mix"):
        envs.make("mixed", evader="mixx")


def test_train_evader_sets_the_training_env_only():
    from msmar_jax import methods
    from msmar_jax.cli import DEFAULT_CONFIG
    from msmar_jax.runs import config, sweep_store

    flee = ["recovery_evader=train"]  # the spec's stage-3 evader
    cfg = config.load(DEFAULT_CONFIG, "quick", ["train_evader=mix", *flee])
    assert cfg.train_env().config.evader == "mix" and cfg.eval_env().config.evader == "flee"
    spec = config.load(DEFAULT_CONFIG, "quick", flee)
    assert spec.train_env().config.evader == spec.eval_evader == "flee"
    assert spec.recovery_env().config.evader == "flee"
    # stages 2 and 3 are new trainings under the mix, stage 1 is shared
    msmar = methods.get("msmar")
    same = [sweep_store.identity(msmar, c, 0, i) for c in (cfg, spec) for i in range(3)]
    assert same[0] == same[3] and same[1] != same[4] and same[2] != same[5]
    with pytest.raises(config.ConfigError, match="train_evader='mixed' must be one of"):
        config.load(DEFAULT_CONFIG, "quick", ["train_evader=mixed"])
    # recovery_evader: stage 3's env alone; stages 1-2 stay shared
    rec = config.load(DEFAULT_CONFIG, "quick", ["recovery_evader_weights=[]"])  # uniform mix
    assert rec.recovery_env().config.evader == "mix" and rec.train_env().config.evader == "flee"
    assert rec.recovery_env().config.mix_weights == ()
    ids = [sweep_store.identity(msmar, rec, 0, i) for i in range(3)]
    assert ids[:2] == same[3:5] and ids[2] != same[5]
    # at their neutral values ("train", []) the keys are left out of stored identities
    assert "recovery_evader" not in sweep_store.flat(spec)
    assert "recovery_evader_weights" not in sweep_store.flat(spec)
    with pytest.raises(config.ConfigError, match="recovery_evader='eval' must be one of"):
        config.load(DEFAULT_CONFIG, "quick", ["recovery_evader=eval"])
    # the default's flee-heavy weights: stage 3's env and identity alone
    default = config.load(DEFAULT_CONFIG, "quick")
    assert default.recovery_env().config.mix_weights == (0.7, 0.1, 0.1, 0.1)
    wids = [sweep_store.identity(msmar, default, 0, i) for i in range(3)]
    assert wids[:2] == ids[:2] and wids[2] not in (ids[2], same[5])
    # without the mix the weights are dropped: `recovery_evader=train` alone is the spec's
    alone = config.load(DEFAULT_CONFIG, "quick", ["recovery_evader=train"])
    assert alone.recovery_evader_weights == ()
    assert sweep_store.identity(msmar, alone, 0, 2) == same[5]
    with pytest.raises(config.ConfigError, match="recovery_evader_weights=.*4 weights in"):
        config.load(DEFAULT_CONFIG, "quick", ["recovery_evader_weights=[1]"])
