"""The game as a batch of E envs with auto-reset in the step, in the form a PyTorch
learner steps it (NumPy in, NumPy out), over two backends:

- :class:`JaxBatch`: the JAX env (`envs.auto_reset_step` vmapped over E, one jitted call
  per step; done envs continue from a fresh start drawn from their own key);
- :class:`NumpyBatch`: the NumPy reference (`numpy_reference.step_batch` +
  `auto_reset_batch`, float64, fresh starts only for the done envs).

:func:`vector_env` wraps either into a `gymnasium.vector.VectorEnv` (autoreset mode
SAME_STEP: a done env's returned observation is its fresh start, the terminal one is in
`infos["final_obs"]`), which skrl's `wrap_env(..., wrapper="gymnasium")` takes. The
env's `steps` counts step calls and `marks[k]` is the `time.perf_counter()` at the
start of step call k (for timing a learner's run from a given step on).
"""

from __future__ import annotations

import time

import numpy as np

BACKENDS = ("jax", "numpy")


class JaxBatch:
    """E envs of `env` (an `envs.PursuitEnv`) stepped by one jitted call."""

    backend = "jax"

    def __init__(self, env, n: int):
        import jax

        import envs as envs_

        self.env, self.n = env, n
        self.obs_size = env.observation_size
        self._reset = jax.jit(lambda key: jax.vmap(env.reset)(jax.random.split(key, n)))
        self._step = jax.jit(jax.vmap(lambda s, a: envs_.auto_reset_step(env, s, a)))
        self.state = None

    def reset(self, seed: int = 0) -> np.ndarray:
        import jax

        self.state = self._reset(jax.random.PRNGKey(seed))
        return np.asarray(self.state.obs)

    def set_state(self, state) -> None:
        """Continue from a batched brax `State` of this env (for tests)."""
        self.state = state

    def step(self, action: np.ndarray):
        """(obs [E, OBS] to continue from, reward [E], terminated [E], truncated [E],
        terminal obs [E, OBS]), NumPy float32 / bool."""
        cont, stepped = self._step(self.state, np.asarray(action, np.float32))
        self.state = cont
        info = stepped.info
        return (
            np.asarray(cont.obs), np.asarray(stepped.reward), np.asarray(info["terminated"]) > 0,
            np.asarray(info["truncated"]) > 0, np.asarray(stepped.obs),
        )  # fmt: skip


class NumpyBatch:
    """E envs of `env` stepped by the NumPy reference (float64 inside, float32 out)."""

    backend = "numpy"

    def __init__(self, env, n: int):
        from envs import numpy_reference as ref

        self.ref, self.n = ref, n
        self.cfg, self.par = env.config, ref.numpy_params(env.params)
        self.obs_size = env.observation_size
        self.rng = np.random.default_rng(0)
        self.state = None

    def reset(self, seed: int = 0) -> np.ndarray:
        self.rng = np.random.default_rng(seed)
        self.state = self.ref.reset_batch(self.cfg, self.par, self.rng, self.n)
        obs = self.ref.observe_batch(self.cfg, self.par, _tuple(self.state.pursuer),
                                     _tuple(self.state.evader), self.state.obstacles)  # fmt: skip
        return obs.astype(np.float32)

    def set_state(self, state) -> None:
        """Continue from a batched brax `State` of the JAX env (its game state)."""
        self.state = self.ref.to_numpy(state.pipeline_state)

    def step(self, action: np.ndarray):
        nxt, obs, reward, info = self.ref.step_batch(self.cfg, self.par, self.state, action,
                                                     self.rng)  # fmt: skip
        done = info.terminated | info.truncated
        final = obs.astype(np.float32)
        if done.any():
            nxt = self.ref.auto_reset_batch(self.cfg, self.par, nxt, info, self.rng)
            fresh = self.ref.observe_batch(self.cfg, self.par, _tuple(nxt.pursuer),
                                           _tuple(nxt.evader), nxt.obstacles)  # fmt: skip
            obs = np.where(done[:, None], fresh, obs)
        self.state = nxt
        return (obs.astype(np.float32), reward.astype(np.float32), np.asarray(info.terminated),
                np.asarray(info.truncated), final)  # fmt: skip


def _tuple(ac) -> tuple:
    names = ("x", "y", "z", "v", "gamma", "psi")
    return tuple(np.asarray(getattr(ac, k), np.float64) for k in names)


def make_batch(backend: str, env, n: int):
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} must be one of {', '.join(BACKENDS)}")
    return (JaxBatch if backend == "jax" else NumpyBatch)(env, n)


def steps_per_s(batch, seconds: float = 1.0, seed: int = 0) -> float:
    """Env steps/s of `batch` with uniform random actions for about `seconds` (after one
    untimed step, which compiles the JAX backend)."""
    rng = np.random.default_rng(seed)
    batch.reset(seed)
    batch.step(rng.uniform(-1, 1, (batch.n, 3)).astype(np.float32))
    steps, t = 0, time.perf_counter()
    while steps == 0 or time.perf_counter() - t < seconds:
        batch.step(rng.uniform(-1, 1, (batch.n, 3)).astype(np.float32))
        steps += batch.n
    return steps / (time.perf_counter() - t)


def vector_env(batch):
    """`batch` as a `gymnasium.vector.VectorEnv` (needs gymnasium)."""
    import gymnasium
    from gymnasium.vector import AutoresetMode, VectorEnv

    class PursuitVectorEnv(VectorEnv):
        metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

        def __init__(self):
            self.batch = batch
            self.num_envs = batch.n
            self.single_observation_space = gymnasium.spaces.Box(
                -np.inf, np.inf, (batch.obs_size,), np.float32
            )
            self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (3,), np.float32)
            self.observation_space = gymnasium.vector.utils.batch_space(
                self.single_observation_space, batch.n
            )
            self.action_space = gymnasium.vector.utils.batch_space(
                self.single_action_space, batch.n
            )
            self.steps, self.marks = 0, []

        def reset(self, *, seed=None, options=None):
            return self.batch.reset(0 if seed is None else int(seed)), {}

        def step(self, actions):
            self.marks.append(time.perf_counter())
            self.steps += 1
            obs, reward, terminated, truncated, final = self.batch.step(np.asarray(actions))
            done = terminated | truncated
            infos = {"final_obs": final, "_final_obs": done} if done.any() else {}
            return obs, reward, terminated, truncated, infos

    return PursuitVectorEnv()
