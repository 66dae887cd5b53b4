"""Actor and critic networks (Flax linen). A network reads the flat env observation;
without an obstacle encoder it sees only the ego block (the pursuit policy), with one it
sees [ego, z] where z encodes the obstacle slots (DESIGN.md §3.2)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs.observation import EGO_SIZE, OBSTACLE_FEATURES
from msmar_jax.encoders import make_encoder


class MLP(nn.Module):
    """Dense layers with ReLU between them; no activation after the last."""

    features: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, width in enumerate(self.features):
            x = nn.Dense(width)(x)
            if i < len(self.features) - 1:
                x = nn.relu(x)
        return x


class ObsTorso(nn.Module):
    """Features of a flat observation [..., OBS]: ego [..., E], or [ego, z] with an
    obstacle encoder over the max_obstacles slots."""

    max_obstacles: int
    encoder: str | None = None
    encoder_hidden: Sequence[int] = (64,)
    encoder_out: int = 64

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        ego = obs[..., :EGO_SIZE]
        if self.encoder is None:
            return ego
        n, f = self.max_obstacles, OBSTACLE_FEATURES
        obstacles = obs[..., EGO_SIZE : EGO_SIZE + n * f].reshape(obs.shape[:-1] + (n, f))
        mask = obs[..., EGO_SIZE + n * f : EGO_SIZE + n * f + n]
        enc = make_encoder(self.encoder, hidden=tuple(self.encoder_hidden), out=self.encoder_out)
        return jnp.concatenate([ego, enc(obstacles, mask)], axis=-1)


class Actor(nn.Module):
    """Deterministic policy: obs [..., OBS] -> action [..., 3] in (-1, 1) (tanh)."""

    hidden: Sequence[int]
    action_size: int
    max_obstacles: int
    encoder: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = ObsTorso(self.max_obstacles, self.encoder)(obs)
        return jnp.tanh(MLP((*self.hidden, self.action_size))(x))


class Critic(nn.Module):
    """Q(s, a): obs [..., OBS], action [..., 3] -> [...]."""

    hidden: Sequence[int]
    max_obstacles: int
    encoder: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = ObsTorso(self.max_obstacles, self.encoder)(obs)
        return MLP((*self.hidden, 1))(jnp.concatenate([x, action], axis=-1))[..., 0]
