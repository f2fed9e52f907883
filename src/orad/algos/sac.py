"""Soft Actor-Critic (Haarnoja et al., 2018), the behaviour-policy learner of the D4RL protocol.

rlkit's settings, which D4RL used: tanh-Gaussian actor and twin critics (256-256), Adam 3e-4, batch 256,
tau 0.005, gamma 0.99, automatic entropy tuning towards -|A|.
    y        = r + gamma (1 - done) (min_i Q'_i(s', a') - alpha log pi(a'|s')),   a' ~ pi(.|s')
    J(Q)     = sum_i E[(Q_i(s, a) - y)^2]
    J(pi)    = E[alpha log pi(a~|s) - min_i Q_i(s, a~)],                            a~ ~ pi(.|s)
    J(alpha) = -E[log alpha * (log pi(a~|s) + target_entropy)]
All three gradients are taken at the same state, then applied (as rlkit does).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from orad import replay
from orad.nets import CriticEnsemble, TanhGaussianActor, tanh_gaussian_act_dim, tanh_gaussian_sample
from orad.options import option


@dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of SAC (rlkit / D4RL defaults)."""

    lr: float = option(3e-4, "Adam learning rate of actor, critics and temperature")
    batch_size: int = option(256, "transitions per mini-batch")
    discount: float = option(0.99, "discount factor gamma")
    tau: float = option(0.005, "Polyak rate of the target critics")
    hidden: tuple[int, ...] = option((256, 256), "hidden layer widths")
    target_entropy_scale: float = option(1.0, "target entropy = -scale * action_dim")


class SACState(struct.PyTreeNode):
    actor: Any
    critic: Any
    critic_target: Any
    log_alpha: jnp.ndarray
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    rng: jax.Array
    step: jnp.ndarray


def _nets(config: SACConfig, act_dim: int):
    return TanhGaussianActor(config.hidden, act_dim), CriticEnsemble(config.hidden, num=2)


def init(config: SACConfig, key: jax.Array, obs_dim: int, act_dim: int) -> SACState:
    actor_key, critic_key, rng = jax.random.split(key, 3)
    actor_net, critic_net = _nets(config, act_dim)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor = actor_net.init(actor_key, obs)["params"]
    critic = critic_net.init(critic_key, obs, act)["params"]
    log_alpha = jnp.zeros(())
    adam = optax.adam(config.lr)
    return SACState(actor=actor, critic=critic, critic_target=critic, log_alpha=log_alpha,
                    actor_opt=adam.init(actor), critic_opt=adam.init(critic), alpha_opt=adam.init(log_alpha),
                    rng=rng, step=jnp.zeros((), jnp.int32))


def gaussian_params(config: SACConfig, actor_params: Any, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(mean, log_std) of the pre-tanh Gaussian."""
    return TanhGaussianActor(config.hidden, tanh_gaussian_act_dim(actor_params)).apply({"params": actor_params}, obs)


def sample_action(config: SACConfig, actor_params: Any, obs: jnp.ndarray, key: jax.Array):
    """Stochastic behaviour action and its log-probability, as D4RL records them."""
    return tanh_gaussian_sample(*gaussian_params(config, actor_params, obs), key)


def act(config: SACConfig, actor_params: Any, obs: jnp.ndarray) -> jnp.ndarray:
    """Deterministic (mean) action."""
    return jnp.tanh(gaussian_params(config, actor_params, obs)[0])


def update(config: SACConfig, state: SACState, batch: replay.Transition) -> tuple[SACState, dict]:
    act_dim = batch.action.shape[-1]
    actor_net, critic_net = _nets(config, act_dim)
    rng, next_key, new_key = jax.random.split(state.rng, 3)
    alpha = jnp.exp(state.log_alpha)
    target_entropy = -config.target_entropy_scale * act_dim

    next_action, next_log_prob = tanh_gaussian_sample(*actor_net.apply({"params": state.actor}, batch.next_obs), next_key)
    next_q = critic_net.apply({"params": state.critic_target}, batch.next_obs, next_action).min(axis=0)
    target = jax.lax.stop_gradient(
        batch.reward + config.discount * (1.0 - batch.done) * (next_q - alpha * next_log_prob)
    )

    def critic_loss_fn(params):
        q = critic_net.apply({"params": params}, batch.obs, batch.action)
        return ((q - target) ** 2).mean(axis=1).sum(), q.mean()

    def actor_loss_fn(params):
        action, log_prob = tanh_gaussian_sample(*actor_net.apply({"params": params}, batch.obs), new_key)
        q = critic_net.apply({"params": state.critic}, batch.obs, action).min(axis=0)
        return (alpha * log_prob - q).mean(), log_prob

    (critic_loss, q_mean), critic_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic)
    (actor_loss, log_prob), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor)
    entropy_gap = jax.lax.stop_gradient(log_prob + target_entropy).mean()
    alpha_grad = -entropy_gap  # d/d log_alpha of -log_alpha * E[log pi + target_entropy]

    adam = optax.adam(config.lr)
    critic_updates, critic_opt = adam.update(critic_grads, state.critic_opt, state.critic)
    actor_updates, actor_opt = adam.update(actor_grads, state.actor_opt, state.actor)
    alpha_updates, alpha_opt = adam.update(alpha_grad, state.alpha_opt, state.log_alpha)
    critic = optax.apply_updates(state.critic, critic_updates)
    new_state = state.replace(
        actor=optax.apply_updates(state.actor, actor_updates),
        critic=critic,
        critic_target=optax.incremental_update(critic, state.critic_target, config.tau),
        log_alpha=optax.apply_updates(state.log_alpha, alpha_updates),
        actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt, rng=rng, step=state.step + 1,
    )
    metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "q_mean": q_mean, "alpha": alpha,
               "entropy": -log_prob.mean()}
    return new_state, metrics
