"""Conservative Q-Learning for continuous actions (Kumar et al., 2020, "CQL(H)", SAC-style).

Policy evaluation, for each critic i, with a' ~ pi(.|s') (no entropy term in the backup, no max-Q backup):
    y      = r + gamma (1 - done) min_j Q'_j(s', a')
    J(Q_i) = E[(Q_i(s, a) - y)^2] + alpha_cql * (E_s[T log sum_k exp(Q_i(s, a_k) / T - log mu(a_k))] - E[Q_i(s, a)])
where the a_k are `n_actions` uniform actions (mu = 0.5^|A|), `n_actions` samples of pi(.|s) and `n_actions`
of pi(.|s'), each scored at the state s and importance-weighted by its density (the official code's
min_q_version 3). With `lagrange_gap > 0` the weight alpha_cql is tuned by dual descent so that the gap term
stays near that value (CQL's Lagrange variant); otherwise it is fixed.
Policy improvement (SAC): J(pi) = E[alpha log pi(a~|s) - min_i Q_i(s, a~)], a~ ~ pi(.|s), with automatic
entropy tuning towards -|A|; then Polyak updates of the target critics.

Choices, following the seed paper where it overrides CQL's own settings: 256-256 networks, Adam 3e-4 for actor
and critics, batch 256, actor, temperature and target updates once every `policy_freq` = 2 critic updates.
From CQL and its re-implementations (official code, CORL, JAX-CORL): alpha_cql 5 with Lagrange off
(JAX-CORL; CORL uses 10), 10 sampled actions of each kind, temperature 1, target entropy -|A|, tau 0.005,
gamma 0.99. Not done: the official code's 40k-step behaviour-cloning warm start of the actor. The policy acts
deterministically at evaluation (tanh of the Gaussian mean); the critic attacks and the actor defense use that
action, and the actor attack maximizes the paper's KL(pi(.|s) || pi(.|s~)) of the Gaussians
(`action_distribution`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from orad import defenses, replay
from orad.algos.common import (Algorithm, Optimized, check_fields, critic_then_actor, first_critic, polyak,
                               sample_rounds, twin_critics)
from orad.defenses import NO_DEFENSE, Defense
from orad.nets import TanhGaussianActor, tanh_gaussian_act_dim, tanh_gaussian_sample
from orad.options import option


@dataclass(frozen=True)
class CQLConfig:
    """Hyperparameters of CQL; defaults are the seed paper's overrides plus CQL's own (see the module text)."""

    cql_alpha: float = option(5.0, "weight of the conservative term (the starting weight when Lagrange-tuned)")
    lagrange_gap: float = option(0.0, "0: fixed cql_alpha; > 0: tune cql_alpha so the gap term stays at this value")
    n_actions: int = option(10, "sampled actions per state, of each kind (uniform, pi(s), pi(s'))")
    temperature: float = option(1.0, "temperature of the log-sum-exp")
    actor_lr: float = option(3e-4, "Adam learning rate of the actor and the entropy temperature")
    critic_lr: float = option(3e-4, "Adam learning rate of the critics (and of the Lagrange weight)")
    batch_size: int = option(256, "transitions per mini-batch")
    discount: float = option(0.99, "discount factor gamma")
    tau: float = option(0.005, "Polyak rate of the target critics")
    policy_freq: int = option(2, "critic updates per actor, temperature and target update")
    hidden: tuple[int, ...] = option((256, 256), "hidden layer widths of actor and critics")

    def validate(self) -> CQLConfig:
        check_fields(self, unit_interval=("discount", "tau"))
        return self


class CQLState(struct.PyTreeNode):
    actor: Optimized
    critic: Optimized
    critic_target: Any
    log_alpha: Optimized  # SAC's entropy temperature, in log space
    log_cql_alpha: Optimized  # the conservative weight (moves only with lagrange_gap > 0)
    rng: jax.Array
    step: jnp.ndarray


def init(config: CQLConfig, key: jax.Array, obs_dim: int, act_dim: int) -> CQLState:
    actor_key, critic_key, rng = jax.random.split(key, 3)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor = TanhGaussianActor(config.hidden, act_dim).init(actor_key, obs)["params"]
    critic = twin_critics(config.hidden).init(critic_key, obs, act)["params"]
    return CQLState(
        actor=Optimized.create(actor, config.actor_lr), critic=Optimized.create(critic, config.critic_lr),
        critic_target=critic, log_alpha=Optimized.create(jnp.zeros(()), config.actor_lr),
        log_cql_alpha=Optimized.create(jnp.log(jnp.asarray(config.cql_alpha, jnp.float32)), config.critic_lr),
        rng=rng, step=jnp.zeros((), jnp.int32),
    )


def action_distribution(config: CQLConfig, actor_params: Any, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(mean, log_std) of the pre-tanh Gaussian pi(.|s), whose std depends on s: what the actor attack's KL
    compares (tanh is a bijection, so the KL of the squashed distributions is the same)."""
    return TanhGaussianActor(config.hidden, tanh_gaussian_act_dim(actor_params)).apply({"params": actor_params}, obs)


def deterministic_action(config: CQLConfig, actor_params: Any, obs: jnp.ndarray) -> jnp.ndarray:
    """The deterministic action tanh(mean(s))."""
    mean, _ = action_distribution(config, actor_params, obs)
    return jnp.tanh(mean)


def act(config: CQLConfig, actor_params: Any, obs: jnp.ndarray, key: jax.Array | None = None) -> jnp.ndarray:
    """The policy acts deterministically at evaluation (the key is unused)."""
    return deterministic_action(config, actor_params, obs)


def actor_params(state: CQLState) -> Any:
    return state.actor.params


def critic_params(state: CQLState) -> Any:
    return state.critic.params


def q_value(config: CQLConfig, critic_params: Any, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """Q1(s, a): the critic the attacks target."""
    return first_critic(config.hidden, critic_params, obs, action)


def _policy_samples(config: CQLConfig, actor_params, obs, key, n: int):
    """n samples of pi(.|s) per state and their log-densities: (n, B, act_dim), (n, B); no gradient."""
    mean, log_std = action_distribution(config, actor_params, obs)
    keys = jax.random.split(key, n)
    actions, log_probs = jax.vmap(lambda k: tanh_gaussian_sample(mean, log_std, k))(keys)
    return jax.lax.stop_gradient(actions), jax.lax.stop_gradient(log_probs)


def critic_step(config: CQLConfig, state: CQLState, batch: replay.Transition, key: jax.Array,
                defense: Defense = NO_DEFENSE):
    """One step on J(Q) with the conservative term (+ the critic defense's penalty); with lagrange_gap > 0 also
    one dual step on the conservative weight."""
    act_dim = batch.action.shape[-1]
    critic_net = twin_critics(config.hidden)
    n, b = config.n_actions, batch.obs.shape[0]
    target_key, uniform_key, current_key, next_key, attack_key = jax.random.split(key, 5)

    next_action, _ = _policy_samples(config, state.actor.params, batch.next_obs, target_key, 1)
    next_q = critic_net.apply({"params": state.critic_target}, batch.next_obs, next_action[0]).min(axis=0)
    target = jax.lax.stop_gradient(batch.reward + config.discount * (1.0 - batch.done) * next_q)

    # The 3n actions per state scored by the conservative term, each with the log-density it was drawn from.
    uniform = jax.random.uniform(uniform_key, (n, b, act_dim), minval=-1.0, maxval=1.0)
    current, current_log_prob = _policy_samples(config, state.actor.params, batch.obs, current_key, n)
    following, following_log_prob = _policy_samples(config, state.actor.params, batch.next_obs, next_key, n)
    sampled = jnp.concatenate([uniform, current, following])  # (3n, B, act_dim)
    log_density = jnp.concatenate([jnp.full((n, b), act_dim * np.log(0.5)), current_log_prob, following_log_prob])
    sampled_obs = jnp.broadcast_to(batch.obs, (3 * n, *batch.obs.shape)).reshape(3 * n * b, -1)
    perturbed = defenses.critic_perturbation(defense, state, batch.obs, attack_key)
    cql_alpha = jnp.exp(state.log_cql_alpha.params)

    def loss_fn(params):
        q_fn = lambda obs, action: critic_net.apply({"params": params}, obs, action)  # noqa: E731
        q, penalty = defenses.critic_terms(defense, q_fn, batch.obs, batch.action, perturbed)  # (2, B)
        q_sampled = q_fn(sampled_obs, sampled.reshape(3 * n * b, act_dim)).reshape(2, 3 * n, b)
        soft_max = config.temperature * jax.nn.logsumexp((q_sampled - log_density) / config.temperature, axis=1)
        gap = (soft_max - q).mean(axis=1)  # (2,): how much the critics favour unseen actions over the data's
        td = ((q - target) ** 2).mean(axis=1)
        loss = (td + cql_alpha * (gap - config.lagrange_gap)).sum() + penalty
        return loss, (td.sum(), gap.mean(), q[0].mean(), penalty)

    (_, (td, gap, q_mean, penalty)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic.params)
    state = state.replace(critic=state.critic.apply(grads), step=state.step + 1)
    if config.lagrange_gap > 0:
        # Dual ascent on alpha_cql >= 0 for the constraint gap <= lagrange_gap (the official code's
        # alpha_prime loss, -alpha_cql * (gap - lagrange_gap) averaged over the twins), in log space.
        weight = state.log_cql_alpha.apply(-cql_alpha * (gap - config.lagrange_gap))
        state = state.replace(log_cql_alpha=weight.replace(params=jnp.clip(weight.params, -10.0, 13.8)))
    return state, {"critic_loss": td, "cql_gap": gap, "q_mean": q_mean, "critic_penalty": penalty}


def actor_step(config: CQLConfig, state: CQLState, batch: replay.Transition, key: jax.Array,
               defense: Defense = NO_DEFENSE):
    """One SAC step on J(pi) (+ the actor defense's penalty), one on the entropy temperature, then the Polyak
    update of the target critics."""
    act_dim = batch.action.shape[-1]
    actor_net, critic_net = TanhGaussianActor(config.hidden, act_dim), twin_critics(config.hidden)
    sample_key, attack_key = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha.params)
    perturbed = defenses.actor_perturbation(defense, state, batch.obs, attack_key)

    def loss_fn(params):
        net_fn = lambda obs: actor_net.apply({"params": params}, obs)  # noqa: E731
        (mean, log_std), penalty = defenses.actor_terms(defense, net_fn, batch.obs, perturbed, batch.action,
                                                        action_of=lambda out: jnp.tanh(out[0]))
        action, log_prob = tanh_gaussian_sample(mean, log_std, sample_key)
        q = critic_net.apply({"params": state.critic.params}, batch.obs, action).min(axis=0)
        return (alpha * log_prob - q).mean() + penalty, (log_prob, penalty)

    (loss, (log_prob, penalty)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor.params)
    alpha_grad = -jax.lax.stop_gradient(log_prob - act_dim).mean()  # d/d log_alpha of -log_alpha E[log pi - |A|]
    state = state.replace(
        actor=state.actor.apply(grads), log_alpha=state.log_alpha.apply(alpha_grad),
        critic_target=polyak(state.critic.params, state.critic_target, config.tau),
    )
    return state, {"actor_loss": loss, "alpha": alpha, "entropy": -log_prob.mean(), "actor_penalty": penalty}


def update(config: CQLConfig, state: CQLState, data: replay.Transition,
           defense: Defense = NO_DEFENSE) -> tuple[CQLState, dict]:
    """`policy_freq` critic steps on fresh mini-batches, then one actor, temperature and target step."""
    rng, sample_key, *step_keys = jax.random.split(state.rng, config.policy_freq + 3)
    state = state.replace(rng=rng)
    n = config.policy_freq
    _, batches = sample_rounds(data, sample_key, n, config.batch_size)
    state, metrics = critic_then_actor(
        state, batches,
        lambda s, batch, i: critic_step(config, s, batch, step_keys[i], defense),
        lambda s, batch: actor_step(config, s, batch, step_keys[n], defense),
        defense, "cql")
    return state, {**metrics, "cql_alpha": jnp.exp(state.log_cql_alpha.params)}


def steps_per_update(config: CQLConfig) -> int:
    return config.policy_freq


ALGORITHM = Algorithm(
    name="cql", title="CQL", summary="Conservative Q-Learning, SAC-style CQL(H) (Kumar et al., 2020)",
    config_cls=CQLConfig, init=init, update=update, act=act, deterministic_action=deterministic_action, actor_params=actor_params,
    critic_params=critic_params, q_value=q_value, steps_per_update=steps_per_update,
    action_distribution=action_distribution, shown_metrics=("cql_gap", "alpha"))
