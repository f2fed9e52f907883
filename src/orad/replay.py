"""Transitions on the device and uniform mini-batch sampling inside jit.

The whole (normalized) dataset lives on the device once as a `Transition` of arrays with a leading axis N;
every seed of a vmapped run reads the same copy (it is passed with `in_axes=None`), so memory does not grow
with the number of seeds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


class Transition(struct.PyTreeNode):
    """A batch of transitions; every field has leading axis B (or N for a whole dataset).

    obs, next_obs: (B, obs_dim) float32, already normalized with the run's observation statistics.
    action: (B, act_dim) float32.  reward: (B,) float32.
    done: (B,) float32, 1.0 only for true terminals; a time-limit truncation is 0.0 so the target bootstraps.
    """

    obs: jnp.ndarray
    action: jnp.ndarray
    reward: jnp.ndarray
    next_obs: jnp.ndarray
    done: jnp.ndarray

    @property
    def size(self) -> int:
        return self.reward.shape[0]


def sample(data: Transition, key: jax.Array, batch_size: int, size=None) -> Transition:
    """Uniformly sample `batch_size` transitions with replacement (as TD3+BC's replay buffer does).

    `size` (may be traced) restricts sampling to the first `size` rows: a growing replay buffer keeps one
    fixed shape, so its compiled update is not rebuilt every time the buffer grows.
    """
    idx = jax.random.randint(key, (batch_size,), 0, data.size if size is None else size)
    return jax.tree.map(lambda x: jnp.take(x, idx, axis=0), data)
