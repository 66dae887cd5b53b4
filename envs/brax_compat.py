"""Compatibility of brax's own trainers with the installed jax, in one place.

brax 0.14's PPO, SAC and APG trainers (and `brax.training.pmap.bcast_local_devices`)
call `jax.device_put_replicated`, which jax 0.10 removed. :func:`install` puts back a
stand-in built on `jax.device_put`; with it, brax's trainers run on `msmar_pursuit`
unchanged:

    from brax.training.agents.ppo import train as ppo
    import envs, envs.brax_compat

    envs.brax_compat.install()
    make_policy, params, metrics = ppo.train(
        environment=envs.make(), num_timesteps=50_000, num_envs=16, episode_length=200,
        batch_size=16, num_minibatches=4,
    )

(The env side needs nothing more: `PursuitEnv.step` keeps every metrics key of the
incoming state, so the metrics brax's wrappers add survive a `lax.scan`.)
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

_AXIS = "device_put_replicated"


def device_put_replicated(x, devices: Sequence):
    """Each leaf of the pytree `x` stacked `len(devices)` times along a new leading axis,
    slice i on `devices[i]` (the semantics of the removed `jax.device_put_replicated`)."""
    if not isinstance(devices, Sequence) or not devices:
        raise ValueError(f"devices={devices!r} must be a non-empty sequence of devices")
    sharding = NamedSharding(Mesh(np.array(devices), (_AXIS,)), PartitionSpec(_AXIS))

    def put(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape), sharding)

    return jax.tree.map(put, x)


def install() -> bool:
    """Install :func:`device_put_replicated` as `jax.device_put_replicated` when jax lacks
    it; idempotent. Returns whether the stand-in is in place (False: jax has its own)."""
    try:
        current = jax.device_put_replicated
    except AttributeError:  # removed (jax >= 0.10 raises it through a deprecation hook)
        current = None
    if current is None:
        jax.device_put_replicated = device_put_replicated
        return True
    return current is device_put_replicated
