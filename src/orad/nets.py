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


def ensemble_member(hidden: Sequence[int], ensemble_params, index: int, obs: jnp.ndarray,
                    action: jnp.ndarray) -> jnp.ndarray:
    """Q_index(s, a) (B,) of a CriticEnsemble's parameters, applied as one plain Q network (its slice of the
    ensemble's parameters): no nn.vmap, so exporters that trace Flax layers one by one (jax2onnx) see it too."""
    import jax

    params = jax.tree.map(lambda p: p[index], ensemble_params["Vmap_QNetwork_0"])
    return _QNetwork(hidden).apply({"params": params}, obs, action)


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


LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # rlkit's clamp for SAC's tanh-Gaussian policy


class TanhGaussianActor(nn.Module):
    """SAC's policy: a = tanh(u), u ~ N(mean(s), std(s)); obs (..., o) -> (mean, log_std), each (..., act_dim)."""

    hidden: Sequence[int]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        out = MLP(self.hidden, 2 * self.act_dim)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def tanh_gaussian_act_dim(actor_params) -> int:
    """The action size of TanhGaussianActor parameters (the last layer outputs mean and log_std)."""
    import jax

    return jax.tree.leaves(actor_params)[-1].shape[-1] // 2


def tanh_gaussian_sample(mean: jnp.ndarray, log_std: jnp.ndarray, key) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Reparameterized sample a = tanh(mean + std * eps) and its log-density (change of variables included)."""
    import jax

    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    log_prob_u = (-0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
    # log(1 - tanh(u)^2) written stably as 2 * (log 2 - u - softplus(-2u)).
    log_det = (2.0 * (jnp.log(2.0) - u - nn.softplus(-2.0 * u))).sum(-1)
    return jnp.tanh(u), log_prob_u - log_det
