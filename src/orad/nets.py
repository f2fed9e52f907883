"""Networks shared by the algorithms: MLPs, a deterministic tanh actor and a twin critic.

The paper (Sec. 5) uses the same shape everywhere: two hidden layers of 256 units with ReLU; the actor ends
in tanh (scaled to the action bound), the critic in a linear unit. The twin critic is one module vmapped over
a leading ensemble axis, so Q1 and Q2 are computed by one batched matmul instead of two hand-made copies.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp


class MLP(nn.Module):
    """ReLU hidden layers, linear output of size `out_dim`."""

    hidden: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out_dim)(x)


class DeterministicActor(nn.Module):
    """pi(s) = max_action * tanh(MLP(s)); obs (..., obs_dim) -> action (..., act_dim)."""

    hidden: Sequence[int]
    act_dim: int
    max_action: float = 1.0

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        return self.max_action * nn.tanh(MLP(self.hidden, self.act_dim)(obs))


class _QNetwork(nn.Module):
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        return MLP(self.hidden, 1)(jnp.concatenate([obs, action], axis=-1))[..., 0]


class CriticEnsemble(nn.Module):
    """`num` independent Q networks; (obs (B, o), action (B, a)) -> Q values (num, B)."""

    hidden: Sequence[int]
    num: int = 2

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        ensemble = nn.vmap(
            _QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num,
        )
        return ensemble(self.hidden)(obs, action)
