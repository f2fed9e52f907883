"""What every algorithm shares: the registry entry's contract, optimizers kept with their transform, the
twin-critic helpers, and one round of the paper's Algorithm 1 with its metrics contract.

An algorithm file holds its config (a frozen dataclass with `validate()`), its networks, its losses, the steps
of one update, and an `ALGORITHM = Algorithm(...)` entry; `orad.algos` lists the entries. `critic_then_actor`
drives an update: a critic step on each of `n` fresh mini-batches (policy evaluation, J(Q)), then one actor
step on the last (policy improvement, J(pi)); each step's metrics meet `CRITIC_STEP_METRICS` /
`ACTOR_STEP_METRICS`, so every algorithm reports `UPDATE_METRICS` by construction. Each algorithm keeps its own
key schedule (how it splits `state.rng`): it is part of its numbers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from orad import replay
from orad.errors import ConfigError
from orad.nets import CriticEnsemble, ensemble_member

CRITIC_STEP_METRICS = ("critic_loss", "q_mean", "critic_penalty")  # critic_loss: J(Q)'s own term, no penalty
ACTOR_STEP_METRICS = ("actor_loss", "actor_penalty")  # actor_loss: J(pi) with the penalty, what is minimized
UPDATE_METRICS = ("critic_loss", "q_mean", "actor_loss", "defense_penalty")  # what training reads and shows


@dataclass(frozen=True)
class Algorithm:
    """An offline RL algorithm as the training loop, checkpoints, defenses, attacks and evaluation see it."""

    name: str  # registry key and `--algo` value
    title: str  # as tables and figures print it
    summary: str  # one line for `--help`
    config_cls: type  # frozen dataclass of hyperparameters, with `validate() -> self`
    init: Callable[..., Any]  # (config, key, obs_dim, act_dim) -> state
    update: Callable[..., Any]  # (config, state, data: Transition, defense) -> (state, metrics); pure, jittable
    act: Callable[..., Any]  # (config, actor_params, normalized_obs, key) -> action (how the policy acts)
    deterministic_action: Callable[..., Any]  # (config, actor_params, normalized_obs) -> action; differentiable
    actor_params: Callable[[Any], Any]  # state -> the parameters `act` and `deterministic_action` need
    critic_params: Callable[[Any], Any]  # state -> the parameters `q_value` needs
    q_value: Callable[..., Any] | None  # (config, critic_params, normalized_obs, action) -> Q (B,); what attacks
    # target (None only for an imported policy without a critic)
    steps_per_update: Callable[[Any], int]  # gradient (critic) steps one `update` call performs
    # (config, actor_params, normalized_obs) -> (mean, log_std) for Gaussian actors; None for deterministic ones
    action_distribution: Callable[..., Any] | None = None
    shown_metrics: tuple[str, ...] = ()  # metrics of its own that progress lines show after UPDATE_METRICS
    # (config, dataset, steps) -> config with its "auto" (0) fields filled from the data and the run's length,
    # applied once when training starts (run.json records the result); None: the config is used as given
    resolve_config: Callable[..., Any] | None = None
    differentiable: bool = True  # False: its functions are host callbacks (an imported black-box policy)
    # (config, key, act_dim) -> (actor_params, normalized_obs) -> action: `act` with its random draws made once
    # from `key` (what an exported file holds); None: `act` draws nothing (it is `act(config, p, obs, None)`)
    frozen_act: Callable[..., Any] | None = None

    def resolved(self, config, dataset, steps: int):
        return config if self.resolve_config is None else self.resolve_config(config, dataset, steps)

    @property
    def actor_divergence(self) -> str:
        """What the actor attack maximizes (paper eq. 6, KL(pi(.|s) || pi(.|s~))): the Gaussian KL for a
        Gaussian actor; for a deterministic one the squared action distance (the KL under a fixed isotropic
        covariance, the paper's eq. 7 with Sigma = I, and the authors' MSE)."""
        return "gaussian_kl" if self.action_distribution is not None else "squared_distance"

    def attack_model(self, config, robust_q=None):
        """The networks' functions the attacks need, for this algorithm with hyperparameters `config`."""
        from orad.attacks import AttackModel, gaussian_kl

        divergence = None
        if self.action_distribution is not None:
            divergence = gaussian_kl(lambda p, obs: self.action_distribution(config, p, obs))
        q = None if self.q_value is None else (lambda p, obs, a: self.q_value(config, p, obs, a))
        return AttackModel(actor=lambda p, obs: self.deterministic_action(config, p, obs), q=q, robust_q=robust_q,
                           action_divergence=divergence, differentiable=self.differentiable)


def check_fields(config, unit_interval: tuple[str, ...] = (), zero_means_auto: tuple[str, ...] = ()) -> None:
    """The checks every hyperparameter config shares: counts and sizes positive (or 0 for the integer fields
    named in `zero_means_auto`), rates and weights finite and non-negative, layer widths positive integers, the
    fields named in `unit_interval` within [0, 1]."""
    for field in dataclasses.fields(config):
        value, flag = getattr(config, field.name), "--" + field.name.replace("_", "-")
        if isinstance(value, bool):
            continue
        if isinstance(value, int) and value < (0 if field.name in zero_means_auto else 1):
            raise ConfigError(f"{flag} must be a positive integer (got {value})")
        if isinstance(value, float) and not (np.isfinite(value) and value >= 0):
            raise ConfigError(f"{flag} must be a non-negative number (got {value})")
        if field.name in unit_interval and value > 1:
            raise ConfigError(f"{flag} must lie in [0, 1] (got {value})")
        if isinstance(value, tuple) and (not value or any(not isinstance(v, int) or v < 1 for v in value)):
            raise ConfigError(f"{flag} must be positive integers (got {','.join(map(str, value))})")


class Optimized(struct.PyTreeNode):
    """Parameters and their Adam state, kept together; `apply(grads)` is one optimizer step.

    The learning rate (and, when `cosine_decay_steps` > 0, its cosine decay to 0 over that many steps) are
    static fields (not traced values), so two states made with the same settings have the same tree structure
    (stackable across seeds, restorable from a checkpoint)."""

    params: Any
    opt_state: Any
    lr: float = struct.field(pytree_node=False)
    cosine_decay_steps: int = struct.field(pytree_node=False, default=0)

    @classmethod
    def create(cls, params, lr: float, cosine_decay_steps: int = 0) -> Optimized:
        return cls(params=params, opt_state=_adam(lr, cosine_decay_steps).init(params), lr=lr,
                   cosine_decay_steps=cosine_decay_steps)

    def apply(self, grads) -> Optimized:
        updates, opt_state = _adam(self.lr, self.cosine_decay_steps).update(grads, self.opt_state, self.params)
        return self.replace(params=optax.apply_updates(self.params, updates), opt_state=opt_state)


def _adam(lr: float, cosine_decay_steps: int) -> optax.GradientTransformation:
    return optax.adam(optax.cosine_decay_schedule(lr, cosine_decay_steps) if cosine_decay_steps else lr)


def twin_critics(hidden) -> CriticEnsemble:
    return CriticEnsemble(hidden, num=2)


def first_critic(hidden, critic_params, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """Q1(s, a) (B,) of a twin ensemble, without evaluating Q2: the critic attacks and actor losses use."""
    return ensemble_member(hidden, critic_params, 0, obs, action)


def twin_td_loss(q: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
    """sum_i E[(Q_i(s, a) - y)^2] for q (2, B)."""
    return ((q - target) ** 2).mean(axis=1).sum()


def twin_td_step(hidden, state, batch: replay.Transition, target: jnp.ndarray, defense, perturbed):
    """One step of the twin critics `state.critic` on sum_i E[(Q_i(s, a) - y)^2] plus the critic defense's
    penalty at the perturbed observations (None: no defense); returns (state with step + 1, critic-step
    metrics). The step the twin-critic algorithms share once they have their targets y."""
    from orad import defenses

    critic = twin_critics(hidden)

    def loss_fn(params):
        q_fn = lambda obs, action: critic.apply({"params": params}, obs, action)  # noqa: E731
        q, penalty = defenses.critic_terms(defense, q_fn, batch.obs, batch.action, perturbed)
        td = twin_td_loss(q, target)
        return td + penalty, (td, q[0].mean(), penalty)

    (_, (td, q_mean, penalty)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic.params)
    state = state.replace(critic=state.critic.apply(grads), step=state.step + 1)
    return state, {"critic_loss": td, "q_mean": q_mean, "critic_penalty": penalty}


def polyak(online, target, tau: float):
    """target <- tau * online + (1 - tau) * target."""
    return optax.incremental_update(online, target, tau)


def sample_rounds(data: replay.Transition, key: jax.Array, steps: int, batch_size: int):
    """(flat, per step): `steps` fresh mini-batches drawn as one sample of steps * batch_size rows, and the same
    rows split into a leading axis of `steps` (one mini-batch per critic step)."""
    flat = replay.sample(data, key, steps * batch_size)
    return flat, jax.tree.map(lambda x: x.reshape(steps, batch_size, *x.shape[1:]), flat)


def critic_then_actor(state, batches: replay.Transition, critic_step, actor_step, defense, name: str = ""):
    """One round of the paper's Algorithm 1: `critic_step(state, batch, i) -> (state, metrics)` on each
    mini-batch of `batches` (leading axis: steps), then `actor_step(state, batch) -> (state, metrics)` on the
    last one. Returns the new state and the round's metrics (critic steps averaged, the actor step's as they
    are, the active defense's penalty as `defense_penalty`)."""
    steps = jax.tree.leaves(batches)[0].shape[0]
    critic_metrics = []
    for i in range(steps):
        batch = jax.tree.map(lambda x: x[i], batches)
        state, metrics = critic_step(state, batch, i)
        critic_metrics.append(_checked(metrics, CRITIC_STEP_METRICS, name, "critic step"))
    state, actor_metrics = actor_step(state, batch)
    _checked(actor_metrics, ACTOR_STEP_METRICS, name, "actor step")
    metrics = {k: jnp.mean(jnp.stack([m[k] for m in critic_metrics])) for k in critic_metrics[0]}
    metrics.update(actor_metrics)
    critic_penalty, actor_penalty = metrics.pop("critic_penalty"), metrics.pop("actor_penalty")
    metrics["defense_penalty"] = critic_penalty if defense.kind == "critic" else actor_penalty
    return state, metrics


def _checked(metrics: dict, required: tuple[str, ...], name: str, where: str) -> dict:
    missing = [k for k in required if k not in metrics]
    if missing:  # raised while tracing, before any training: the contract is met by construction or not at all
        raise TypeError(f"algorithm {name or '?'}: its {where} must report {', '.join(required)} "
                        f"(missing {', '.join(missing)})")
    return metrics
