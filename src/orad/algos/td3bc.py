"""TD3+BC (Fujimoto & Gu, 2021, "A Minimalist Approach to Offline Reinforcement Learning").

Policy evaluation (TD3's clipped double-Q with target policy smoothing):
    y = r + gamma * (1 - done) * min_i Q'_i(s', clip(pi'(s') + clip(N(0, sigma), -c, c), -a_max, a_max))
    J(Q) = sum_i E[(Q_i(s, a) - y)^2]
Policy improvement, every `policy_freq` critic updates, with the weight w = alpha / E|Q_1(s, pi(s))| (no
gradient; the TD3+BC paper's lambda, metric `q_weight`):
    J(pi) = -w * E[Q_1(s, pi(s))] + E[(pi(s) - a)^2]
followed by Polyak updates of both target networks with rate tau.

One call of `update` performs `policy_freq` critic updates and one actor update. It is pure and jittable;
the training loop scans it many times per host call and vmaps it over seeds. A defense (defenses.py) adds
its regularizer to J(Q) or J(pi).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from orad import defenses, replay
from orad.algos.common import (Algorithm, Optimized, check_fields, critic_then_actor, first_critic, polyak,
                               sample_rounds, twin_critics, twin_td_step)
from orad.defenses import NO_DEFENSE, Defense
from orad.nets import DeterministicActor
from orad.options import option


@dataclass(frozen=True)
class TD3BCConfig:
    """Hyperparameters of TD3+BC; defaults are the paper's (and sfujim/TD3_BC's)."""

    alpha: float = option(2.5, "weight of the Q term against behaviour cloning (lambda = alpha / mean|Q|)")
    actor_lr: float = option(3e-4, "Adam learning rate of the actor")
    critic_lr: float = option(3e-4, "Adam learning rate of the critics")
    batch_size: int = option(256, "transitions per mini-batch")
    discount: float = option(0.99, "discount factor gamma")
    tau: float = option(0.005, "Polyak rate of the target networks")
    policy_noise: float = option(0.2, "std of the target policy smoothing noise")
    noise_clip: float = option(0.5, "clip of the target policy smoothing noise")
    policy_freq: int = option(2, "critic updates per actor and target update")
    hidden: tuple[int, ...] = option((256, 256), "hidden layer widths of actor and critics")
    max_action: float = option(1.0, "action bound; actions lie in [-max_action, max_action]")

    def validate(self) -> TD3BCConfig:
        check_fields(self, unit_interval=("discount", "tau"))
        return self


class TD3BCState(struct.PyTreeNode):
    actor: Optimized
    critic: Optimized
    actor_target: Any
    critic_target: Any
    rng: jax.Array
    step: jnp.ndarray  # critic updates done so far (the "gradient steps" a run is measured in)


def _actor_net(config: TD3BCConfig, act_dim: int) -> DeterministicActor:
    return DeterministicActor(config.hidden, act_dim, config.max_action)


def init(config: TD3BCConfig, key: jax.Array, obs_dim: int, act_dim: int) -> TD3BCState:
    actor_key, critic_key, rng = jax.random.split(key, 3)
    obs = jnp.zeros((1, obs_dim), jnp.float32)
    act = jnp.zeros((1, act_dim), jnp.float32)
    actor = _actor_net(config, act_dim).init(actor_key, obs)["params"]
    critic = twin_critics(config.hidden).init(critic_key, obs, act)["params"]
    return TD3BCState(actor=Optimized.create(actor, config.actor_lr), critic=Optimized.create(critic, config.critic_lr),
                      actor_target=actor, critic_target=critic, rng=rng, step=jnp.zeros((), jnp.int32))


def deterministic_action(config: TD3BCConfig, actor_params: Any, obs: jnp.ndarray) -> jnp.ndarray:
    """Deterministic action for normalized observations (..., obs_dim)."""
    act_dim = jax.tree.leaves(actor_params)[-1].shape[-1]  # the bias of the last layer
    return _actor_net(config, act_dim).apply({"params": actor_params}, obs)


def act(config: TD3BCConfig, actor_params: Any, obs: jnp.ndarray, key: jax.Array | None = None) -> jnp.ndarray:
    """The policy acts deterministically: pi(s) (the key is unused)."""
    return deterministic_action(config, actor_params, obs)


def actor_params(state: TD3BCState) -> Any:
    return state.actor.params


def critic_params(state: TD3BCState) -> Any:
    return state.critic.params


def q_value(config: TD3BCConfig, critic_params: Any, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """Q1(s, a) for normalized observations (B, obs_dim): the critic the attacks use (as the authors did)."""
    return first_critic(config.hidden, critic_params, obs, action)


def smoothed_target_actions(config: TD3BCConfig, state: TD3BCState, next_obs: jnp.ndarray, key: jax.Array):
    """TD3's target policy smoothing: clip(pi'(s') + clip(N(0, sigma), -c, c), -a_max, a_max)."""
    pi_next = deterministic_action(config, state.actor_target, next_obs)
    noise = jnp.clip(config.policy_noise * jax.random.normal(key, pi_next.shape), -config.noise_clip, config.noise_clip)
    return jnp.clip(pi_next + noise, -config.max_action, config.max_action)


def td_targets(config: TD3BCConfig, state: TD3BCState, batch: replay.Transition, noise_key: jax.Array) -> jnp.ndarray:
    """y = r + gamma (1 - done) min_i Q'_i(s', a~'); no gradient flows through it."""
    next_action = smoothed_target_actions(config, state, batch.next_obs, noise_key)
    target_q = twin_critics(config.hidden).apply({"params": state.critic_target}, batch.next_obs, next_action).min(axis=0)
    return jax.lax.stop_gradient(batch.reward + config.discount * (1.0 - batch.done) * target_q)


def critic_step(config: TD3BCConfig, state: TD3BCState, batch: replay.Transition, target: jnp.ndarray,
                defense: Defense = NO_DEFENSE, key: jax.Array | None = None):
    """One step on J(Q) (+ the critic defense's penalty) towards the precomputed TD targets."""
    perturbed = defenses.critic_perturbation(defense, state, batch.obs, key)

    return twin_td_step(config.hidden, state, batch, target, defense, perturbed)


def actor_step(config: TD3BCConfig, state: TD3BCState, batch: replay.Transition, defense: Defense = NO_DEFENSE,
               key: jax.Array | None = None):
    """One step on J(pi) (+ the actor defense's penalty), then the Polyak updates of both targets."""
    actor = _actor_net(config, batch.action.shape[-1])
    perturbed = defenses.actor_perturbation(defense, state, batch.obs, key)

    def loss_fn(params):
        pi_fn = lambda obs: actor.apply({"params": params}, obs)  # noqa: E731
        pi, penalty = defenses.actor_terms(defense, pi_fn, batch.obs, perturbed, batch.action)
        q = first_critic(config.hidden, state.critic.params, batch.obs, pi)  # only Q1 enters the actor loss
        q_weight = jax.lax.stop_gradient(config.alpha / jnp.abs(q).mean())
        bc = ((pi - batch.action) ** 2).mean()
        loss = -q_weight * q.mean() + bc + penalty
        return loss, {"actor_loss": loss, "bc_term": bc, "q_weight": q_weight, "actor_penalty": penalty}

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor.params)
    actor_state = state.actor.apply(grads)
    state = state.replace(
        actor=actor_state,
        actor_target=polyak(actor_state.params, state.actor_target, config.tau),
        critic_target=polyak(state.critic.params, state.critic_target, config.tau),
    )
    return state, metrics


def update(config: TD3BCConfig, state: TD3BCState, data: replay.Transition,
           defense: Defense = NO_DEFENSE) -> tuple[TD3BCState, dict]:
    """`policy_freq` critic updates on fresh mini-batches, then one actor + target update on the last one.

    The target networks only move at the actor step, so the TD targets of all `policy_freq` critic mini-batches
    are computed up front in one forward pass over policy_freq * batch_size rows: the same numbers as computing
    them step by step, with wider (faster) matrix products.
    """
    rng, sample_key, noise_key, attack_key = jax.random.split(state.rng, 4)
    state = state.replace(rng=rng)
    n, b = config.policy_freq, config.batch_size
    attack_keys = jax.random.split(attack_key, n + 1)
    flat, batches = sample_rounds(data, sample_key, n, b)
    targets = td_targets(config, state, flat, noise_key).reshape(n, b)
    return critic_then_actor(
        state, batches,
        lambda s, batch, i: critic_step(config, s, batch, targets[i], defense, attack_keys[i]),
        lambda s, batch: actor_step(config, s, batch, defense, attack_keys[n]),
        defense, "td3bc")


def steps_per_update(config: TD3BCConfig) -> int:
    """Gradient (critic) steps one `update` call performs."""
    return config.policy_freq


ALGORITHM = Algorithm(
    name="td3bc", title="TD3+BC", summary="TD3 with a behaviour-cloning term (Fujimoto & Gu, 2021)",
    config_cls=TD3BCConfig, init=init, update=update, act=act, deterministic_action=deterministic_action, actor_params=actor_params,
    critic_params=critic_params, q_value=q_value, steps_per_update=steps_per_update,
    shown_metrics=("bc_term", "q_weight"))
