"""rejax (pure JAX) DDPG on the game, timed as `msmar bench peers` runs it.

rejax 0.1.3 ships TD3, SAC, PPO, DQN, IQN and PQN, but no DDPG. DDPG is TD3 with one
critic, no target-policy smoothing and no policy delay, so :class:`DDPG` is rejax's
`TD3` with `num_critics = 1`, `target_noise = 0`, `policy_delay = 1`, `num_epochs` =
updates per env step, and its critic loss written for one critic (TD3's unpacks two);
its own networks (`DeterministicPolicy`, `QNetwork`) at the shape's widths with ReLU.
rejax's choices kept: one learning rate for both networks (1e-3 here), element-wise
gradient clipping (off: `max_grad_norm` inf), polyak 0.995 (= tau 0.005). Exploration
noise 0.2, gamma 0.99, replay 200k, learning from the first step whose replay holds a
batch (`fill_buffer`). The periodic evaluation rejax runs inside `train` is replaced by
a no-op (the bench times learning, and ours has none inside its chunks either).

Seeds: `jax.vmap(algo.train)` over keys (rejax's own recipe), one compiled call; on N
devices the same call with the keys sharded over a "runs" mesh (jit partitions the
vmapped axis: N blocks of runs at once).
Timing: a first training fills the replay (untimed); a second, compiled before it is
timed, continues from its state (`train(train_state=...)`) for the timed steps.
"""

from __future__ import annotations

import time

from msmar_jax.peers.shapes import Shape, make_env


def algorithm(shape: Shape, scenario: str, total_steps: int):
    import jax
    import jax.numpy as jnp
    import optax
    from flax import linen as nn
    from rejax import TD3
    from rejax.networks import DeterministicPolicy, QNetwork

    from msmar_jax.peers.gymnax_env import GymnaxPursuit

    class DDPG(TD3):
        @classmethod
        def create_agent(cls, config, env, env_params):
            hidden = tuple(config.pop("hidden"))
            space = env.action_space(env_params)
            actor = DeterministicPolicy(int(space.shape[0]), (space.low, space.high),
                                        hidden_layer_sizes=hidden, activation=nn.relu)  # fmt: skip
            critic = QNetwork(hidden_layer_sizes=hidden, activation=nn.relu)
            return {"actor": actor, "critic": critic}

        def update_critic(self, ts, minibatch):
            def loss(params):
                action = self.actor.apply(ts.actor_target_params, minibatch.next_obs)
                q_next = self.vmap_critic(ts.critic_target_params, minibatch.next_obs, action)[0]
                target = minibatch.reward + (1 - minibatch.done) * self.gamma * q_next
                q = self.vmap_critic(params, minibatch.obs, minibatch.action)[0]
                return optax.l2_loss(q, jax.lax.stop_gradient(target)).mean()

            grads = jax.grad(loss)(ts.critic_ts.params)
            return ts.replace(critic_ts=ts.critic_ts.apply_gradients(grads=grads))

    env = GymnaxPursuit(make_env(scenario))
    algo = DDPG.create(
        env=env, env_params=env.default_params, hidden=shape.hidden,
        num_envs=shape.envs, batch_size=shape.batch, buffer_size=shape.buffer,
        fill_buffer=shape.batch, num_epochs=shape.updates_per_step, num_critics=1,
        policy_delay=1, target_noise=0.0, target_noise_clip=0.0, exploration_noise=0.2,
        learning_rate=1e-3, gamma=0.99, polyak=0.995, max_grad_norm=jnp.inf,
        total_timesteps=total_steps * shape.envs, eval_freq=total_steps * shape.envs,
        skip_initial_evaluation=True,
    )  # fmt: skip
    return algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))


def cell(shape: Shape, scenario: str, runs: int, fill: int, steps: int, devices: int = 1) -> dict:
    """Train `fill` vector steps (the replay fill, untimed), then time `steps` more from
    that state (rejax's `train(train_state=...)`), compiled before it is timed; with
    `devices` > 1 the runs are split over that many devices (`runs` a multiple)."""
    import jax

    first, rest = algorithm(shape, scenario, fill), algorithm(shape, scenario, steps)

    def start(key):
        return first.train(key)[0]

    def more(ts):
        return rest.train(train_state=ts)[0]

    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    if devices > 1:  # the vmapped runs axis sharded over the devices (jit partitions it)
        import numpy as np
        from jax.sharding import Mesh, NamedSharding
        from jax.sharding import PartitionSpec as P

        mesh = Mesh(np.asarray(jax.devices()[:devices]), ("runs",))
        keys = jax.device_put(keys, NamedSharding(mesh, P("runs")))
    return _run(start, more, keys, runs, shape, steps, devices)


def _run(start, more, keys, runs, shape, steps, devices):
    import jax
    import rejax

    if runs > 1:
        start, more = jax.jit(jax.vmap(start)), jax.jit(jax.vmap(more))
    else:
        start, more, keys = jax.jit(start), jax.jit(more), keys[0]
    ts = jax.block_until_ready(start(keys))
    t = time.perf_counter()
    compiled = more.lower(ts).compile()
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(compiled(ts))
    wall = time.perf_counter() - t
    return {
        "env_steps": steps * shape.envs * runs, "updates": steps * shape.updates_per_step * runs,
        "wall_s": wall, "compile_s": compile_s, "env_backend": "jax",
        "rejax": getattr(rejax, "__version__", "0.1.3"), "devices": devices,
    }  # fmt: skip
