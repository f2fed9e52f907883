"""Implicit Q-Learning (Kostrikov, Nair & Levine, 2022, "Offline Reinforcement Learning with Implicit Q-Learning").

IQL never queries Q at actions outside the data. Policy evaluation, on one mini-batch per update:
    J(V) = E[L2_tau(min_i Q'_i(s, a) - V(s))],   L2_tau(u) = |tau - 1(u < 0)| u^2   (expectile regression)
    y    = r + gamma (1 - done) V(s')
    J(Q) = sum_i E[(Q_i(s, a) - y)^2]
Policy extraction (advantage-weighted regression) on the same mini-batch:
    J(pi) = -E[min(exp(beta (min_i Q'_i(s, a) - V(s))), 100) log pi(a|s)]
then the Polyak update of the target critics. The V and Q steps run first (the driver's critic step), then
the actor step: the official code runs V, actor, Q, but the actor reads only V and the target critics and Q
only V, so the order gives the same numbers.

Choices, all from the IQL paper and its official code (ikostrikov/implicit_q_learning) for MuJoCo locomotion:
expectile tau 0.7, inverse temperature beta 3.0 (the paper's "temperature"), 256-256 V, twin Q and actor
networks, Adam 3e-4 everywhere with the actor's rate cosine-decayed to 0 over the run (the original decays
over its 1M steps; here over the run's own steps unless set), discount 0.99, Polyak rate 0.005, batch 256,
the exponentiated advantage clipped at 100. The actor is a Gaussian with mean tanh(MLP(s)) and a learned
state-independent log-std clipped to [-10, 2], no tanh squashing of the distribution; it acts with its mean.
Rewards are scaled by 1000 / (max - min episode return of the dataset), the official code's normalization for
locomotion (`reward_scale` 0 resolves it from the data when training starts; run.json records the value).
The critic attacks and the critic defense use Q1 of the online twin (as for the other algorithms); the actor
attack maximizes the KL of the Gaussians, which with a state-independent std is the squared mean distance
weighted by 1 / (2 sigma^2).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from orad import defenses, replay
from orad.algos.common import (Algorithm, Optimized, check_fields, critic_then_actor, first_critic, polyak,
                               sample_rounds, twin_critics, twin_td_step)
from orad.defenses import NO_DEFENSE, Defense
from orad.errors import ConfigError
from orad.nets import MLP
from orad.options import option

LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0  # the official code's clamp of the actor's log-std
ADVANTAGE_WEIGHT_MAX = 100.0  # exp(beta * A) is clipped here (official code)
RETURN_SCALE = 1000.0  # rewards * RETURN_SCALE / (max - min episode return): the official locomotion scaling


@dataclass(frozen=True)
class IQLConfig:
    """Hyperparameters of IQL; defaults are the IQL paper's for MuJoCo locomotion (see the module text)."""

    expectile: float = option(0.7, "expectile tau of the value regression (0.5: the mean, -> 1: the max)")
    beta: float = option(3.0, "inverse temperature of the advantage weights exp(beta * A) (the paper's 3.0)")
    actor_lr: float = option(3e-4, "Adam learning rate of the actor (cosine-decayed to 0)")
    critic_lr: float = option(3e-4, "Adam learning rate of the twin Q critics")
    value_lr: float = option(3e-4, "Adam learning rate of the value network V")
    actor_decay_steps: int = option(0, "steps of the actor's cosine decay (0: the run's steps)")
    reward_scale: float = option(0.0, "rewards are multiplied by this (0: 1000 / (max - min episode return) of "
                                      "the dataset, the official locomotion scaling)")
    batch_size: int = option(256, "transitions per mini-batch")
    discount: float = option(0.99, "discount factor gamma")
    tau: float = option(0.005, "Polyak rate of the target critics")
    hidden: tuple[int, ...] = option((256, 256), "hidden layer widths of actor, critics and V")

    def validate(self) -> IQLConfig:
        check_fields(self, unit_interval=("expectile", "discount", "tau"), zero_means_auto=("actor_decay_steps",))
        return self


def resolve_config(config: IQLConfig, dataset, steps: int) -> IQLConfig:
    """The fields left at 0 ("auto"), from the dataset and the run's length."""
    scale = config.reward_scale
    if not scale:
        returns = dataset.episode_returns
        spread = float(returns.max() - returns.min()) if returns.size else 0.0
        scale = RETURN_SCALE / spread if spread > 0 else 1.0
    return dataclasses.replace(config, reward_scale=float(scale), actor_decay_steps=config.actor_decay_steps or steps)


class GaussianActor(nn.Module):
    """pi(.|s) = N(tanh(MLP(s)), diag(exp(log_std))^2) with a learned state-independent log_std."""

    hidden: tuple[int, ...]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        mean = jnp.tanh(MLP(self.hidden, self.act_dim)(obs))
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_dim,))
        return mean, jnp.broadcast_to(jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX), mean.shape)


class IQLState(struct.PyTreeNode):
    actor: Optimized
    critic: Optimized
    value: Optimized
    critic_target: Any
    rng: jax.Array
    step: jnp.ndarray


def init(config: IQLConfig, key: jax.Array, obs_dim: int, act_dim: int) -> IQLState:
    actor_key, critic_key, value_key, rng = jax.random.split(key, 4)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor = GaussianActor(config.hidden, act_dim).init(actor_key, obs)["params"]
    critic = twin_critics(config.hidden).init(critic_key, obs, act)["params"]
    value = MLP(config.hidden, 1).init(value_key, obs)["params"]
    return IQLState(
        actor=Optimized.create(actor, config.actor_lr, cosine_decay_steps=config.actor_decay_steps),
        critic=Optimized.create(critic, config.critic_lr), value=Optimized.create(value, config.value_lr),
        critic_target=critic, rng=rng, step=jnp.zeros((), jnp.int32))


def _act_dim(actor_params) -> int:
    return actor_params["log_std"].shape[-1]


def action_distribution(config: IQLConfig, actor_params: Any, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(mean, log_std) of the Gaussian pi(.|s)."""
    return GaussianActor(config.hidden, _act_dim(actor_params)).apply({"params": actor_params}, obs)


def deterministic_action(config: IQLConfig, actor_params: Any, obs: jnp.ndarray) -> jnp.ndarray:
    """The deterministic action: the Gaussian's mean."""
    return action_distribution(config, actor_params, obs)[0]


def act(config: IQLConfig, actor_params: Any, obs: jnp.ndarray, key: jax.Array | None = None) -> jnp.ndarray:
    """The policy acts with its mean at evaluation, as the official code (the key is unused)."""
    return deterministic_action(config, actor_params, obs)


def actor_params(state: IQLState) -> Any:
    return state.actor.params


def critic_params(state: IQLState) -> Any:
    return state.critic.params


def q_value(config: IQLConfig, critic_params: Any, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """Q1(s, a): the critic the attacks target."""
    return first_critic(config.hidden, critic_params, obs, action)


def _value(config: IQLConfig, params, obs: jnp.ndarray) -> jnp.ndarray:
    return MLP(config.hidden, 1).apply({"params": params}, obs)[..., 0]


def _target_q(config: IQLConfig, state: IQLState, batch: replay.Transition) -> jnp.ndarray:
    return twin_critics(config.hidden).apply({"params": state.critic_target}, batch.obs, batch.action).min(axis=0)


def expectile_loss(diff: jnp.ndarray, expectile: float) -> jnp.ndarray:
    """E[|tau - 1(u < 0)| u^2] for u = diff."""
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff ** 2).mean()


def critic_step(config: IQLConfig, state: IQLState, batch: replay.Transition, key: jax.Array,
                defense: Defense = NO_DEFENSE):
    """Policy evaluation: one expectile step on V, then one step on J(Q) (+ the critic defense's penalty)
    towards r + gamma V(s') with the new V."""
    target_q = jax.lax.stop_gradient(_target_q(config, state, batch))

    def value_loss(params):
        return expectile_loss(target_q - _value(config, params, batch.obs), config.expectile)

    v_loss, v_grads = jax.value_and_grad(value_loss)(state.value.params)
    state = state.replace(value=state.value.apply(v_grads))
    next_v = _value(config, state.value.params, batch.next_obs)
    reward = batch.reward * config.reward_scale
    target = jax.lax.stop_gradient(reward + config.discount * (1.0 - batch.done) * next_v)
    perturbed = defenses.critic_perturbation(defense, state, batch.obs, key)

    state, metrics = twin_td_step(config.hidden, state, batch, target, defense, perturbed)
    return state, {**metrics, "value_loss": v_loss}


def actor_step(config: IQLConfig, state: IQLState, batch: replay.Transition, key: jax.Array,
               defense: Defense = NO_DEFENSE):
    """Advantage-weighted regression of the actor onto the data actions (+ the actor defense's penalty), then
    the Polyak update of the target critics."""
    advantage = _target_q(config, state, batch) - _value(config, state.value.params, batch.obs)
    weight = jax.lax.stop_gradient(jnp.minimum(jnp.exp(config.beta * advantage), ADVANTAGE_WEIGHT_MAX))
    actor = GaussianActor(config.hidden, batch.action.shape[-1])
    perturbed = defenses.actor_perturbation(defense, state, batch.obs, key)

    def loss_fn(params):
        net_fn = lambda obs: actor.apply({"params": params}, obs)  # noqa: E731
        (mean, log_std), penalty = defenses.actor_terms(defense, net_fn, batch.obs, perturbed, batch.action,
                                                        action_of=lambda out: out[0])
        log_prob = (-0.5 * ((batch.action - mean) / jnp.exp(log_std)) ** 2 - log_std
                    - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
        loss = -(weight * log_prob).mean() + penalty
        return loss, {"actor_loss": loss, "actor_penalty": penalty, "advantage": advantage.mean(),
                      "weight": weight.mean()}

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor.params)
    state = state.replace(actor=state.actor.apply(grads),
                          critic_target=polyak(state.critic.params, state.critic_target, config.tau))
    return state, metrics


def update(config: IQLConfig, state: IQLState, data: replay.Transition,
           defense: Defense = NO_DEFENSE) -> tuple[IQLState, dict]:
    """One V, Q and actor step on one fresh mini-batch, then the target update."""
    if not config.reward_scale or not config.actor_decay_steps:  # checked while tracing: a config error, loud
        raise ConfigError("IQL's reward_scale / actor_decay_steps are 0 (auto): resolve them first with "
                          "orad.algos.iql.ALGORITHM.resolved(config, dataset, steps)")
    rng, sample_key, critic_key, actor_key = jax.random.split(state.rng, 4)
    state = state.replace(rng=rng)
    _, batches = sample_rounds(data, sample_key, 1, config.batch_size)
    return critic_then_actor(
        state, batches,
        lambda s, batch, i: critic_step(config, s, batch, critic_key, defense),
        lambda s, batch: actor_step(config, s, batch, actor_key, defense),
        defense, "iql")


def steps_per_update(config: IQLConfig) -> int:
    return 1


ALGORITHM = Algorithm(
    name="iql", title="IQL", summary="Implicit Q-Learning: expectile V, AWR actor (Kostrikov et al., 2022)",
    config_cls=IQLConfig, init=init, update=update, act=act, deterministic_action=deterministic_action, actor_params=actor_params,
    critic_params=critic_params, q_value=q_value, steps_per_update=steps_per_update,
    action_distribution=action_distribution, resolve_config=resolve_config,
    shown_metrics=("value_loss", "advantage"))
