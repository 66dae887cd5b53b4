"""MSMAR-RL learners, discriminator, recovery policy, training and evaluation.

policy = msmar_jax.load_policy(run_dir)   # obs [..., OBS] -> action [..., 3]
"""


def load_policy(run_dir, seed: int = 0, policy: str = "combined"):
    """See :func:`msmar_jax.runs.run_io.load_policy` (imported lazily: it pulls in JAX)."""
    from msmar_jax.runs.run_io import load_policy as _load

    return _load(run_dir, seed=seed, policy=policy)
