"""The baselines and msmar_spec as methods (docs/method.md 3.6): their configs, the stage
sharing across methods, the warm start from the pursuit policy, the matched budget and
the negative reward, each against an oracle (the pursuit actor itself, hand sums)."""

from __future__ import annotations

import pathlib
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from msmar_jax import methods
from msmar_jax.core import ddpg, lagrangian, replay
from msmar_jax.methods import from_pursuit
from msmar_jax.methods.negative_reward import NegativeRewardConfig
from msmar_jax.runs import config, sweep_store

CONFIG = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "configs" / "msmar.toml"


def _cfg(*sets, profile="full"):
    return config.load(CONFIG, profile, list(sets))


def test_every_method_reads_the_one_config_file():
    for name in methods.NAMES:
        cfg = _cfg(f"method={name}")
        assert cfg.method == name
        assert [s.name for s in methods.get(name).stages][0] == "pursuit"
    with pytest.raises(config.ConfigError, match="method='dqn' must be one of 'msmar'"):
        _cfg("method=dqn")


def test_msmar_spec_pins_the_spec_recovery_stage_over_the_file():
    base = _cfg()
    assert base.recovery.bc_weight == 0.4 and base.recovery_demo == "shield"
    spec = _cfg("method=msmar_spec")
    assert spec.recovery.bc_weight == 0.0 and spec.recovery_demo == "random"
    assert spec.recovery.closing_weight == 0.0 and spec.recovery.capture_bonus == 0.0
    assert base.disc.encoder == "attention" and spec.disc.encoder is None
    # --set still wins over the method's overlay
    assert _cfg("method=msmar_spec", "recovery.bc_weight=0.3").recovery.bc_weight == 0.3


def test_stage_one_and_two_are_shared_across_methods_and_stage_three_is_not():
    cfgs = {n: _cfg(f"method={n}") for n in methods.NAMES}
    ident = {n: [sweep_store.identity(methods.get(n), c, 0, i)
                 for i in range(len(methods.get(n).stages))] for n, c in cfgs.items()}  # fmt: skip
    firsts = {v[0] for v in ident.values()}
    assert len(firsts) == 1  # every method's stage 1: one training per seed
    # msmar_spec pins the spec's curriculum: MSMAR's discriminator on it is shared
    # and the spec's flat-MLP discriminator (MSMAR's default encodes the slots with attention)
    spec_disc = sweep_store.identity(
        methods.get("msmar"), _cfg("level_obstacles=[]", "disc.encoder=none"), 0, 1
    )
    assert spec_disc != sweep_store.identity(methods.get("msmar"), _cfg("level_obstacles=[]"), 0, 1)
    assert ident["msmar_spec"][1] == spec_disc
    assert ident["msmar"][1] != ident["msmar_spec"][1]  # the default's 16 obstacles: another
    assert ident["msmar"][2] != ident["msmar_spec"][2]  # the recovery stage is not shared
    assert ident["negative_reward"][1] != ident["primal_dual"][1]
    assert sweep_store.identity(methods.get("msmar"), cfgs["msmar"], 1, 0) != ident["msmar"][0]
    # a single-step discriminator is another stage-2 training, stage 1 still shared
    n1 = _cfg("disc.n_heads=1")
    assert sweep_store.identity(methods.get("msmar"), n1, 0, 0) == ident["msmar"][0]
    assert sweep_store.identity(methods.get("msmar"), n1, 0, 1) != ident["msmar"][1]
    # the baselines' tables never change MSMAR's identities (they are not its keys)
    k = _cfg("negative_reward.kappa=3.0", "primal_dual.cost_limit=2.0")
    assert [sweep_store.identity(methods.get("msmar"), k, 0, i) for i in range(3)] == ident["msmar"]


def test_the_baseline_starts_exactly_as_the_pursuit_policy():
    cfg = NegativeRewardConfig(method="negative_reward")
    env = cfg.train_env()
    obs = jax.random.normal(jax.random.PRNGKey(1), (32, env.observation_size))
    pursuit = cfg.pursuit.actor().init(jax.random.PRNGKey(2), obs[:1])
    mine = cfg.baseline.ddpg.actor().init(jax.random.PRNGKey(3), obs[:1])
    start = from_pursuit.warm_start(pursuit, mine)
    want = cfg.pursuit.actor().apply(pursuit, obs)
    got = cfg.baseline.ddpg.actor().apply(start, obs)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert not np.allclose(cfg.baseline.ddpg.actor().apply(mine, obs), want, atol=1e-3)
    # the obstacles still reach the actor's gradient (the zeroed rows learn)
    loss = lambda p: jnp.sum(cfg.baseline.ddpg.actor().apply(p, obs))  # noqa: E731
    g = jax.grad(loss)(start)["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert float(jnp.abs(g[envs.EGO_SIZE :]).sum()) > 0


def _one_step(name, *sets):
    """A baseline stage's learning of one env step (`from_pursuit.critic_first`) at small
    shapes on a replay of random transitions: (stage, cfg, hyper, learner, buf, learn)
    with learn(learner, frozen) the jitted step's learner."""
    cfg = _cfg(f"method={name}", "baseline.ddpg.actor_hidden=[16]",
               "pursuit.actor_hidden=[16]", "baseline.ddpg.critic_hidden=[16]",
               "baseline.ddpg.batch_size=8", "chunk_steps=3", *sets)  # fmt: skip
    stage, b = methods.get(name).stages[1], cfg.baseline.ddpg
    hyper = {name: stage.hyper(cfg)}
    n, size = b.envs_per_seed, cfg.train_env().observation_size
    k = jax.random.split(jax.random.PRNGKey(1), 5)
    learner = ddpg.init_ddpg(k[0], b, size)
    if stage.objective.init_learner is not None:
        learner = stage.objective.init_learner(cfg, k[1], learner)
    obs = jax.random.normal(k[2], (n, size))
    item = ddpg.Transition(obs=obs, action=jax.random.uniform(k[3], (n, 3)),
                           reward=jax.random.normal(k[4], (n,)), next_obs=obs,
                           terminated=jnp.zeros(n), cost=jnp.ones(n) if name == "primal_dual"
                           else None)  # fmt: skip
    buf = replay.add(replay.init_replay(jax.tree.map(lambda a: a[0], item), 64), item)
    spec = types.SimpleNamespace(ddpg=b)
    stepped = types.SimpleNamespace(metrics={"g": jnp.zeros(n)}, done=jnp.zeros(n, bool))
    learn = jax.jit(lambda lr, frozen: from_pursuit.critic_first(
        stage, cfg, spec, lr, buf, k[1], hyper, None, stepped, frozen))  # fmt: skip
    return stage, cfg, hyper, learner, buf, learn


def _with_updates(name, learner, u):
    if name == "primal_dual":
        return learner.replace(ddpg=learner.ddpg.replace(updates=u))
    return learner.replace(updates=u)


def _changed(a, b):
    return [not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                   strict=True)]  # fmt: skip


@pytest.mark.parametrize("name", ["negative_reward", "primal_dual"])
def test_only_the_critics_learn_until_the_critic_warmup_ends(name):
    # small shapes; the oracle is the params themselves (unchanged, or every leaf changed)
    stage, cfg, _, learner, _, learn = _one_step(name, "baseline.critic_warmup_chunks=2")
    obj = stage.objective
    critic = lambda lr: lr.ddpg.critic_params if name == "primal_dual" else lr.critic_params  # noqa: E731
    before = learn(_with_updates(name, learner, jnp.int32(2 * 3 - 1)), {})[0]  # 2 chunks x 3
    last = learn(_with_updates(name, learner, jnp.int32(2 * 3)), {})[0]
    assert not any(_changed(obj.actor_of(before), obj.actor_of(learner)))
    assert all(_changed(critic(before), critic(learner)))
    assert all(_changed(obj.actor_of(last), obj.actor_of(learner)))
    with pytest.raises(config.ConfigError, match="baseline.critic_warmup_chunks=144 must be below"):
        _cfg(f"method={name}", "baseline.critic_warmup_chunks=144")


@pytest.mark.parametrize("name", ["negative_reward", "primal_dual"])
def test_the_anchor_clones_the_frozen_pursuit_actor_on_the_sampled_states(name):
    # the oracle: the core update called by hand on the same sampled batch with the
    # pursuit actor's actions as its demo actions and the anchor weight as the bc weight
    stage, cfg, hyper, learner, buf, learn = _one_step(name, "baseline.anchor_weight=2.5")
    assert stage.static(cfg) == (("baseline.uses_anchor", True),)
    assert stage.static(_cfg(f"method={name}")) == ()  # off: the stored identities' facts
    size = cfg.train_env().observation_size
    pursuit = cfg.pursuit.actor().init(jax.random.PRNGKey(7), jnp.zeros((1, size)))
    got, metrics = learn(learner, {"pursuit": pursuit})
    h, b = hyper[name], cfg.baseline.ddpg
    key = jax.random.split(jax.random.split(jax.random.PRNGKey(1), 5)[1], 1)[0]  # update 0's
    batch = replay.sample(buf, key, b.batch_size)
    assert batch.demo_action is None  # the replay holds no demo actions: sampled states' only
    demo = cfg.pursuit.actor().apply(pursuit, batch.obs)
    batch = batch.replace(demo_action=demo)
    if name == "primal_dual":
        cost = jnp.zeros(b.envs_per_seed)
        dual = lagrangian.dual_step(learner, cost, jnp.zeros(b.envs_per_seed, bool), h)
        want, _ = lagrangian.update(b, dual, batch, h, h.anchor_weight)
    else:
        want, _ = ddpg.update(b, learner, batch, h.ddpg, h.anchor_weight)
    obj = stage.objective
    for x, y in zip(jax.tree.leaves(obj.actor_of(got)), jax.tree.leaves(obj.actor_of(want)),
                    strict=True):  # fmt: skip
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    assert float(metrics["bc_loss"]) == pytest.approx(
        float(jnp.mean((cfg.baseline.ddpg.actor().apply(obj.actor_of(learner), batch.obs)
                        - demo) ** 2)), rel=1e-5)  # fmt: skip
    # without the anchor the same step moves the actor elsewhere
    _, _, _, _, _, plain = _one_step(name)
    other = obj.actor_of(plain(learner, {})[0])
    assert any(_changed(other, obj.actor_of(got)))


def test_a_new_key_at_its_neutral_value_keeps_the_committed_trainings():
    # the oracle: the reproduction's committed stage results, stored before the key existed
    store = CONFIG.parents[1] / "results" / "reproduce_full" / "results"
    spec = "level_obstacles=[]"  # the former default's curriculum (12 obstacles at level 3)
    # slot_fraction (0.4 since stop 45) changes every stage that reads an encoder: at 0
    # (every slot, its neutral value) the stored trainings from before the key are found
    every = ("baseline.ddpg.slot_fraction=0",)
    for name in ("negative_reward", "primal_dual"):
        # the recovery learner's slot_fraction is not read by a baseline (`ignores`)
        own = _cfg(f"method={name}", "recovery.ddpg.slot_fraction=0")
        assert sweep_store.identity(methods.get(name), own, 0, 1) == sweep_store.identity(
            methods.get(name), _cfg(f"method={name}"), 0, 1
        )
        # recovery.danger_weight (MSMAR's reward, default 1 since those trainings) and how
        # the discriminator is fitted (disc.fit_steps, 48,000 since) are not read by a
        # baseline: its identity leaves them out (the stage's `ignores`); the size of the
        # discriminator's rollouts is its budget, so it is in; level_obstacles (default
        # [2, 4, 8, 16] since) is its training curriculum: the default's and the former
        # defaults' trainings are all stored
        for sets, found in (((), 8), (every, 8), ((spec,), 0), ((spec, *every), 8),
                            (("recovery.danger_weight=0",), 8),
                            ((spec, *every, "disc.fit_steps=4000", "disc.lr=3e-4"), 8),
                            (("level_obstacles=[2, 4, 8, 8]",), 0),
                            (("disc.rollout_envs=128",), 0),
                            (("baseline.critic_warmup_chunks=10",), 0)):  # fmt: skip
            cfg = _cfg(f"method={name}", *sets)
            ids = [sweep_store.identity(methods.get(name), cfg, s, 1) for s in range(8)]
            assert sum((store / name / f"{i}.msgpack").is_file() for i in ids) == found
    assert "baseline.critic_warmup_chunks" not in sweep_store.flat(_cfg())
    # MSMAR's stage 3 on the former discriminator (4,000 fit steps, the spec's curriculum):
    # recovery.danger_weight at 0 is the former default's training (stored before the key
    # existed), at 1 the danger_weight sweep's; on 48,000 the store holds the former
    # default's (danger weight 1) and today's (16 obstacles at the last level) only
    # (all on the flat-MLP discriminator, disc.encoder = none, the default before the
    # attention encoder); the attention discriminator's every-slot record and today's
    # default (slot_fraction 0.4) are stored too
    # (every one of them trained stage 3 against flee alone: recovery_evader = "train", the
    # default until stop 47's flee-heavy mix, which is stored too)
    mlp, flee = "disc.encoder=none", "recovery_evader=train"
    every = ("disc.slot_fraction=0", "recovery.ddpg.slot_fraction=0")
    swept = store.parent / "sweeps" / "danger_weight" / "results" / "recovery"
    for sets, here, there in ((("recovery.danger_weight=0",), 8, 0), ((), 8, 8),
                              (("recovery.danger_weight=4",), 0, 8)):  # fmt: skip
        cfg = _cfg(spec, mlp, "disc.fit_steps=4000", flee, *every, *sets)
        ids = [sweep_store.identity(methods.get("msmar"), cfg, s, 2) for s in range(8)]
        assert sum((store / "recovery" / f"{i}.msgpack").is_file() for i in ids) == here
        assert sum((swept / f"{i}.msgpack").is_file() for i in ids) == there
    for sets, here in (((), 8), ((flee,), 8), ((flee, *every), 8), ((flee, mlp, *every), 8),
                       ((flee, spec, mlp, *every), 8), ((*every,), 0),
                       (("recovery_evader_weights=[]",), 0),
                       ((flee, "recovery.ddpg.slot_fraction=0"), 0),
                       ((flee, spec, mlp, *every, "recovery.danger_weight=0"), 0)):  # fmt: skip
        ids = [sweep_store.identity(methods.get("msmar"), _cfg(*sets), s, 2) for s in range(8)]
        assert sum((store / "recovery" / f"{i}.msgpack").is_file() for i in ids) == here


def test_the_baselines_get_msmars_stage_two_and_three_env_steps():
    cfg = _cfg()
    disc = 4 * 64 * 1000  # levels x rollout envs x rollout steps
    recovery = (4 + 4 * 20) * 250 * 16  # (warm-up + levels x chunks) x chunk steps x envs
    assert from_pursuit.budget_chunks(cfg, 16) == (disc + recovery) // (250 * 16) == 148
    blocks = from_pursuit.budget_blocks(cfg, 16)
    assert [(b.learn, b.chunks, b.level) for b in blocks] == [
        (False, 4, 0), (True, 36, 0), (True, 36, 1), (True, 36, 2), (True, 36, 3)]  # fmt: skip
    stage, mine = methods.get("negative_reward").stages[1], _cfg("method=negative_reward")
    steps = sum(b.chunks for b in stage.blocks(mine)) * stage.env_steps(mine)
    assert steps == disc + recovery
    odd = _cfg("disc.rollout_steps=999")  # not a whole number of chunks: rounded up
    assert from_pursuit.budget_chunks(odd, 16) == 148
    assert sum(b.chunks for b in from_pursuit.budget_blocks(odd, 16)) == 148


def test_negative_reward_is_r_minus_kappa_clamped_g():
    from msmar_jax.methods import negative_reward

    hyper = negative_reward.NegativeRewardHyper(
        ddpg.Hyper.make(), jnp.float32(2.5), jnp.float32(0.0)
    )  # kappa, anchor weight
    r = np.array([0.3, -1.0, 0.7, 0.0], np.float32)
    g = np.array([-0.4, 0.2, 1.3, 0.0], np.float32)
    stepped = types.SimpleNamespace(reward=jnp.asarray(r), metrics={"g": jnp.asarray(g)})
    want = [0.3 - 0.0, -1.0 - 2.5 * 0.2, 0.7 - 2.5 * 1.3, 0.0]
    np.testing.assert_allclose(negative_reward.reward(hyper, stepped), want, rtol=1e-6)


def test_primal_dual_cost_is_one_in_danger():
    from msmar_jax.methods import primal_dual

    stepped = types.SimpleNamespace(metrics={"g": jnp.asarray([-0.1, 0.0, 1e-6, 2.0])})
    np.testing.assert_array_equal(primal_dual.cost(stepped), [0.0, 0.0, 1.0, 1.0])


def test_baseline_config_errors_name_the_key():
    with pytest.raises(config.ConfigError, match=r"baseline\.ddpg\.actor_hidden=\[64\] must equal"):
        _cfg("method=primal_dual", "baseline.ddpg.actor_hidden=[64]")
    with pytest.raises(config.ConfigError, match="baseline.ddpg.encoder must be one of"):
        _cfg("method=negative_reward", "baseline.ddpg.encoder=none")
    with pytest.raises(config.ConfigError, match="primal_dual.lambda_init=5.0 must be <="):
        _cfg("method=primal_dual", "primal_dual.lambda_init=5.0", "primal_dual.lambda_max=1.0")
    # a msmar run does not check the baselines' learner
    assert _cfg("baseline.ddpg.actor_hidden=[64]").method == "msmar"
