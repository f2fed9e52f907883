"""Batch-Constrained deep Q-learning for continuous actions (Fujimoto, Meger & Precup, 2019).

A conditional VAE G(a | s) models the data's actions; a perturbation network xi(s, a) in [-Phi, Phi] nudges
its samples; twin critics score them. With candidates a_k = clip(a~_k + xi'(s', a~_k)), a~_k ~ G(. | s'):
    VAE      L_G   = E[(D(s, z) - a)^2] + 0.5 KL(N(mu(s, a), sigma(s, a)) || N(0, 1)),   z ~ encoder
    critic   y     = r + gamma (1 - done) max_k [lmbda min_j Q'_j(s', a_k) + (1 - lmbda) max_j Q'_j(s', a_k)]
             J(Q)  = sum_i E[(Q_i(s, a) - y)^2]
    actor    J(xi) = -E[Q_1(s, clip(a~ + xi(s, a~)))],  a~ ~ G(. | s)
Acting: `n_action_samples` candidates per state, the one with the highest Q_1.

Choices: the seed paper's overrides (critics and perturbation network 256-256, Adam 3e-4, batch 256, actor
and target updates once every `policy_freq` = 2 critic updates). BCQ's policy is the pair (G, xi), so both
train in the policy-improvement step, on the same mini-batch, once every `policy_freq` critic steps (the
original trains G every iteration); BCQ's own settings otherwise: VAE 750-750 with latent 2|A|, log-std clamped to [-4, 15],
latent samples clipped to [-0.5, 0.5], Phi 0.05, lmbda 0.75, 10 candidates (the paper's number; the current
sfujim/BCQ code and d3rlpy use 100), tau 0.005, gamma 0.99.

BCQ's action is a sampled argmax with no gradient. Attacks and the actor defense use the differentiable
surrogate pi~(s) = clip(a0 + xi(s, a0)), a0 = D(s, z = 0): the VAE's mean action perturbed once, the action
BCQ's candidates scatter around. The actor defense smooths both parts of the policy with one s~ per step:
lambda * E[(D(s~, 0) - D(s, 0))^2] joins the VAE's loss and lambda * E[(pi~(s~) - pi~(s))^2] (with D fixed)
the perturbation network's (xi alone moves an action by at most Phi, so smoothing it alone would barely
change BCQ's sensitivity).
"""

from __future__ import annotations

from collections.abc import Sequence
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
from orad.nets import MLP
from orad.options import option


@dataclass(frozen=True)
class BCQConfig:
    """Hyperparameters of BCQ; defaults are the seed paper's overrides plus BCQ's own (see the module text)."""

    phi: float = option(0.05, "largest perturbation xi of a VAE action, as a fraction of the action bound")
    lmbda: float = option(0.75, "weight of the min over the twin target critics (1 - lmbda on the max)")
    n_action_samples: int = option(10, "VAE candidates per state, for the target and for acting")
    actor_lr: float = option(3e-4, "Adam learning rate of the perturbation network")
    critic_lr: float = option(3e-4, "Adam learning rate of the critics")
    vae_lr: float = option(3e-4, "Adam learning rate of the VAE")
    batch_size: int = option(256, "transitions per mini-batch")
    discount: float = option(0.99, "discount factor gamma")
    tau: float = option(0.005, "Polyak rate of the target networks")
    policy_freq: int = option(2, "critic (and VAE) updates per perturbation-network and target update")
    hidden: tuple[int, ...] = option((256, 256), "hidden layer widths of the critics and the perturbation network")
    vae_hidden: tuple[int, ...] = option((750, 750), "hidden layer widths of the VAE's encoder and decoder")
    max_action: float = option(1.0, "action bound; actions lie in [-max_action, max_action]")

    def validate(self) -> BCQConfig:
        check_fields(self, unit_interval=("discount", "tau", "lmbda"))
        return self


class VAE(nn.Module):
    """Conditional VAE over actions: encode (s, a) -> (mu, log_std) of z; decode (s, z) -> a."""

    hidden: Sequence[int]
    act_dim: int
    max_action: float

    def setup(self):
        self.encoder = MLP(self.hidden, 4 * self.act_dim)  # mean and log-std of a 2|A|-dim latent
        self.decoder = MLP(self.hidden, self.act_dim)

    def encode(self, obs, action):
        mean, log_std = jnp.split(self.encoder(jnp.concatenate([obs, action], -1)), 2, axis=-1)
        return mean, jnp.clip(log_std, -4.0, 15.0)

    def decode(self, obs, z):
        return self.max_action * jnp.tanh(self.decoder(jnp.concatenate([obs, z], -1)))

    def __call__(self, obs, action, key):
        mean, log_std = self.encode(obs, action)
        z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return self.decode(obs, z), mean, log_std


class Perturbation(nn.Module):
    """xi(s, a): a -> clip(a + phi * max_action * tanh(MLP(s, a)), -max_action, max_action)."""

    hidden: Sequence[int]
    act_dim: int
    phi: float
    max_action: float

    @nn.compact
    def __call__(self, obs, action):
        xi = self.phi * self.max_action * jnp.tanh(MLP(self.hidden, self.act_dim)(jnp.concatenate([obs, action], -1)))
        return jnp.clip(action + xi, -self.max_action, self.max_action)


class BCQState(struct.PyTreeNode):
    vae: Optimized
    actor: Optimized  # the perturbation network
    critic: Optimized
    actor_target: Any
    critic_target: Any
    rng: jax.Array
    step: jnp.ndarray


def _vae(config: BCQConfig, act_dim: int) -> VAE:
    return VAE(config.vae_hidden, act_dim, config.max_action)


def _perturbation(config: BCQConfig, act_dim: int) -> Perturbation:
    return Perturbation(config.hidden, act_dim, config.phi, config.max_action)


def init(config: BCQConfig, key: jax.Array, obs_dim: int, act_dim: int) -> BCQState:
    vae_key, actor_key, critic_key, noise_key, rng = jax.random.split(key, 5)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    vae = _vae(config, act_dim).init(vae_key, obs, act, noise_key)["params"]
    actor = _perturbation(config, act_dim).init(actor_key, obs, act)["params"]
    critic = twin_critics(config.hidden).init(critic_key, obs, act)["params"]
    return BCQState(
        vae=Optimized.create(vae, config.vae_lr), actor=Optimized.create(actor, config.actor_lr),
        critic=Optimized.create(critic, config.critic_lr), actor_target=actor, critic_target=critic, rng=rng,
        step=jnp.zeros((), jnp.int32),
    )


def _act_dim(vae_params: Any) -> int:
    return vae_params["decoder"][f"Dense_{len(vae_params['decoder']) - 1}"]["bias"].shape[-1]


def _decode(config: BCQConfig, vae_params, obs, key: jax.Array | None):
    """VAE actions for obs (B, o): z ~ N(0, 1) clipped to [-0.5, 0.5], or z = 0 without a key."""
    act_dim = _act_dim(vae_params)
    shape = (*obs.shape[:-1], 2 * act_dim)
    z = jnp.zeros(shape) if key is None else jnp.clip(jax.random.normal(key, shape), -0.5, 0.5)
    return _vae(config, act_dim).apply({"params": vae_params}, obs, z, method=VAE.decode)


def _perturb(config: BCQConfig, actor_params, obs, action):
    return _perturbation(config, action.shape[-1]).apply({"params": actor_params}, obs, action)


def deterministic_action(config: BCQConfig, actor_params: Any, obs: jnp.ndarray) -> jnp.ndarray:
    """The differentiable surrogate pi~(s) = clip(a0 + xi(s, a0)), a0 = D(s, z = 0)."""
    a0 = _decode(config, jax.lax.stop_gradient(actor_params["vae"]), obs, None)
    return _perturb(config, actor_params["actor"], obs, a0)


def _best_candidate(config: BCQConfig, actor_params: Any, obs: jnp.ndarray, latents: jnp.ndarray) -> jnp.ndarray:
    """Of `n_action_samples` perturbed VAE candidates per state (obs (..., o); latents (..., n, 2a), or (n, 2a)
    shared by every state), the one with the highest Q1. Written with broadcasts and a one-hot sum rather than
    repeat/reshape/gather, so an exporter's graph of it has no data-dependent shapes."""
    n = config.n_action_samples
    obs_n = obs[..., None, :] + jnp.zeros((n, 1), obs.dtype)  # (..., n, o)
    latents = latents + jnp.zeros_like(obs_n[..., :1])  # (..., n, 2a)
    decoded = _vae(config, _act_dim(actor_params["vae"])).apply({"params": actor_params["vae"]}, obs_n, latents,
                                                                method=VAE.decode)
    candidates = _perturb(config, actor_params["actor"], obs_n, decoded)
    q = q_value(config, actor_params["critic"], obs_n, candidates)  # (..., n)
    best = jax.nn.one_hot(jnp.argmax(q, axis=-1), n, dtype=candidates.dtype)
    return (candidates * best[..., None]).sum(axis=-2)


def _latents(key: jax.Array, shape: tuple[int, ...], act_dim: int) -> jnp.ndarray:
    return jnp.clip(jax.random.normal(key, (*shape, 2 * act_dim)), -0.5, 0.5)


def act(config: BCQConfig, actor_params: Any, obs: jnp.ndarray, key: jax.Array) -> jnp.ndarray:
    """BCQ's action: the best of `n_action_samples` candidates, from latents z ~ N(0, 1) clipped to
    [-0.5, 0.5], drawn afresh for every state."""
    latents = _latents(key, (*obs.shape[:-1], config.n_action_samples), _act_dim(actor_params["vae"]))
    return _best_candidate(config, actor_params, obs, latents)


def frozen_act(config: BCQConfig, key: jax.Array, act_dim: int):
    """BCQ's action with its n latents drawn once from `key` and shared by every state: a deterministic
    function of (actor_params, obs), which is what an exported file (ONNX holds no random numbers) can hold."""
    latents = _latents(key, (config.n_action_samples,), act_dim)
    return lambda actor_params, obs: _best_candidate(config, actor_params, obs, latents)


def actor_params(state: BCQState) -> Any:
    return {"vae": state.vae.params, "actor": state.actor.params, "critic": state.critic.params}


def critic_params(state: BCQState) -> Any:
    return state.critic.params


def q_value(config: BCQConfig, critic_params: Any, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """Q1(s, a): the critic BCQ's actor maximizes and the attacks target."""
    return first_critic(config.hidden, critic_params, obs, action)


def vae_step(config: BCQConfig, state: BCQState, batch: replay.Transition, key: jax.Array,
             defense: Defense = NO_DEFENSE, perturbed: jnp.ndarray | None = None):
    """One step on the VAE's loss (+ the actor defense's penalty on its mean action D(s, 0))."""
    vae = _vae(config, batch.action.shape[-1])

    def loss_fn(params):
        reconstruction, mean, log_std = vae.apply({"params": params}, batch.obs, batch.action, key)
        recon = ((reconstruction - batch.action) ** 2).mean()
        kl = -0.5 * (1 + 2 * log_std - mean**2 - jnp.exp(2 * log_std)).mean()
        mean_action = lambda obs: _decode(config, params, obs, None)  # noqa: E731
        _, penalty = defenses.actor_terms(defense, mean_action, batch.obs, perturbed, batch.action)
        return recon + 0.5 * kl + penalty, recon

    (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.vae.params)
    return state.replace(vae=state.vae.apply(grads)), loss


def critic_step(config: BCQConfig, state: BCQState, batch: replay.Transition, key: jax.Array,
                defense: Defense = NO_DEFENSE):
    """One step on J(Q) (+ the critic defense's penalty) towards BCQ's soft clipped double-Q target."""
    critic = twin_critics(config.hidden)
    n, b = config.n_action_samples, batch.obs.shape[0]
    decode_key, attack_key = jax.random.split(key)
    next_obs = jnp.repeat(batch.next_obs, n, axis=0)  # (B * n, o)
    candidates = _perturb(config, state.actor_target, next_obs, _decode(config, state.vae.params, next_obs, decode_key))
    target_q = critic.apply({"params": state.critic_target}, next_obs, candidates)  # (2, B * n)
    target_q = config.lmbda * target_q.min(axis=0) + (1 - config.lmbda) * target_q.max(axis=0)
    target_q = target_q.reshape(b, n).max(axis=1)
    target = jax.lax.stop_gradient(batch.reward + config.discount * (1.0 - batch.done) * target_q)
    perturbed = defenses.critic_perturbation(defense, state, batch.obs, attack_key)

    return twin_td_step(config.hidden, state, batch, target, defense, perturbed)


def actor_step(config: BCQConfig, state: BCQState, batch: replay.Transition, key: jax.Array,
               defense: Defense = NO_DEFENSE, perturbed: jnp.ndarray | None = None):
    """One step of the perturbation network on -Q1 (+ the actor defense's penalty on the surrogate), then the
    Polyak updates of both targets."""
    sampled = jax.lax.stop_gradient(_decode(config, state.vae.params, batch.obs, key))

    def loss_fn(params):
        surrogate = lambda obs: deterministic_action(config, {"vae": state.vae.params, "actor": params}, obs)  # noqa: E731
        _, penalty = defenses.actor_terms(defense, surrogate, batch.obs, perturbed, batch.action)
        q = q_value(config, state.critic.params, batch.obs, _perturb(config, params, batch.obs, sampled))
        return -q.mean() + penalty, penalty

    (loss, penalty), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor.params)
    actor = state.actor.apply(grads)
    state = state.replace(
        actor=actor,
        actor_target=polyak(actor.params, state.actor_target, config.tau),
        critic_target=polyak(state.critic.params, state.critic_target, config.tau),
    )
    return state, {"actor_loss": loss, "actor_penalty": penalty}


def update(config: BCQConfig, state: BCQState, data: replay.Transition,
           defense: Defense = NO_DEFENSE) -> tuple[BCQState, dict]:
    """`policy_freq` critic steps on fresh mini-batches, then one VAE, perturbation-network and target step."""
    n, b = config.policy_freq, config.batch_size
    rng, sample_key, vae_key, actor_key, attack_key, *step_keys = jax.random.split(state.rng, n + 5)
    state = state.replace(rng=rng)
    _, batches = sample_rounds(data, sample_key, n, b)

    def policy_step(s, batch):  # BCQ's policy is the pair (G, xi): both train here, with one s~ for the two
        perturbed = defenses.actor_perturbation(defense, s, batch.obs, attack_key)
        s, vae_loss = vae_step(config, s, batch, vae_key, defense, perturbed)
        s, metrics = actor_step(config, s, batch, actor_key, defense, perturbed)
        return s, {**metrics, "vae_loss": vae_loss}

    return critic_then_actor(
        state, batches, lambda s, batch, i: critic_step(config, s, batch, step_keys[i], defense), policy_step,
        defense, "bcq")


def steps_per_update(config: BCQConfig) -> int:
    return config.policy_freq


ALGORITHM = Algorithm(
    name="bcq", title="BCQ", summary="Batch-Constrained deep Q-learning (Fujimoto, Meger & Precup, 2019)",
    config_cls=BCQConfig, init=init, update=update, act=act, deterministic_action=deterministic_action, actor_params=actor_params,
    critic_params=critic_params, q_value=q_value, steps_per_update=steps_per_update, shown_metrics=("vae_loss",),
    frozen_act=frozen_act)
