"""Observation attacks: the eps-ball, projected gradient descent, and the paper's four attacks (Sec. 4.2).

Threat model: the attacker replaces the observation s by s~ in B(s, eps) = {x : ||x - s||_inf <= eps}, where
s is the *normalized* observation the networks see (dataset mean/std), so in raw units the ball has radius
eps * std per dimension (as in the authors' code and RORL). Optionally the ball is intersected with the
training data's observation range (the authors clip perturbed states to it); the box always keeps s itself.

PGD (Madry et al.): random start U(-eps, eps), `steps` sign-gradient steps of `step_size`, projection onto
the ball (and range) after every step. Paper defaults: eps 0.05, 5 steps, step 0.01.

    random          s~ = s + N(0, eps), clipped to the ball      (the paper's equation)
    random_uniform  s~ = s + U(-eps, eps)                         (the authors' code)
    critic          s~ = argmin_{B} Q(s, pi(s~))                  (Q at the clean state, first critic)
    robust_critic   s~ = argmin_{B} Q_R(s, pi(s~))                (Q_R fitted on test rollouts: robust_critic.py)
    actor           s~ = argmax_{B} D(pi(.|s), pi(.|s~))          (MAD; D = squared action distance, optionally
                                                                   Sigma^-1-weighted, for deterministic actors)

An attack is a pure function `attack(params, obs, key) -> perturbed obs` on a batch (B, obs_dim), built from
an `AttackModel` (the networks' apply functions), so it works for any algorithm that supplies them, and can be
vmapped over seeds (params with a leading axis) and jitted. Algorithms whose actor is a Gaussian supply
`action_divergence=gaussian_kl(...)`. BCQ selects actions by a sampled argmax, which has no gradient; its
attacks differentiate the surrogate pi~(s) = a0 + xi(s, a0), a0 = decoder(s, z = 0) (the VAE's mean action
perturbed once), the deterministic action BCQ's candidates scatter around.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from orad.errors import ConfigError
from orad.options import option

ATTACKS = ("random", "random_uniform", "critic", "robust_critic", "actor")


@dataclass(frozen=True)
class AttackConfig:
    """The eps-ball and the PGD that searches it."""

    eps: float = option(0.05, "L-inf radius in normalized observation units (raw radius eps * std)")
    steps: int = option(5, "PGD steps")
    step_size: float = option(0.01, "PGD step (sign of the gradient times this)")
    random_start: bool = option(True, "start PGD at a uniform random point of the ball")
    clip_to_data_range: bool = option(True, "also keep s~ inside the training data's observation range")

    def validate(self) -> AttackConfig:
        if not np.isfinite(self.eps) or self.eps < 0:
            raise ConfigError(f"--eps must be a non-negative number (got {self.eps})")
        if not isinstance(self.steps, int) or self.steps < 0:
            raise ConfigError(f"--steps must be a non-negative integer (got {self.steps})")
        if not np.isfinite(self.step_size) or self.step_size < 0:
            raise ConfigError(f"--step-size must be a non-negative number (got {self.step_size})")
        return self


class AttackModel(NamedTuple):
    """What attacks need of one seed's networks, as pure functions of (params, normalized inputs)."""

    actor: Callable[[Any, jnp.ndarray], jnp.ndarray]  # (actor params, obs (B, o)) -> action (B, a)
    q: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray]  # (critic params, obs, action) -> Q (B,)
    robust_q: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray] | None = None  # Q_R, when fitted
    action_divergence: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray] | None = None  # (actor p, s, s~)


def ball_bounds(obs: jnp.ndarray, eps: float, lower=None, upper=None) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Per-dimension box of B(s, eps), intersected with [lower, upper] widened to contain s."""
    lo, hi = obs - eps, obs + eps
    if lower is not None:
        lo = jnp.maximum(lo, jnp.minimum(lower, obs))
    if upper is not None:
        hi = jnp.minimum(hi, jnp.maximum(upper, obs))
    return lo, hi


def pgd(objective: Callable[[jnp.ndarray], jnp.ndarray], obs: jnp.ndarray, key: jax.Array, config: AttackConfig,
        lower=None, upper=None) -> jnp.ndarray:
    """Maximize `objective` (a scalar: the sum of per-sample terms) over the ball around each row of `obs`."""
    lo, hi = ball_bounds(obs, config.eps, lower, upper)
    start = obs + jax.random.uniform(key, obs.shape, minval=-config.eps, maxval=config.eps) if config.random_start \
        else obs
    x = jnp.clip(start, lo, hi)
    grad = jax.grad(objective)

    def step(_, x):
        return jnp.clip(x + config.step_size * jnp.sign(grad(x)), lo, hi)

    return jax.lax.fori_loop(0, config.steps, step, x, unroll=True)


def squared_action_distance(sigma_inv: jnp.ndarray | None = None):
    """MAD's divergence for deterministic actors: (pi(s) - pi(s~))^T Sigma^-1 (pi(s) - pi(s~))."""
    def divergence(actor, params, obs, perturbed):
        diff = actor(params, perturbed) - jax.lax.stop_gradient(actor(params, obs))
        weighted = diff if sigma_inv is None else diff @ sigma_inv
        return (weighted * diff).sum(-1)

    return divergence


def gaussian_kl(distribution: Callable[[Any, jnp.ndarray], tuple[jnp.ndarray, jnp.ndarray]]):
    """MAD's divergence for Gaussian actors: KL(pi(.|s) || pi(.|s~)) of diagonal Gaussians.

    `distribution(params, obs) -> (mean, log_std)`. (For tanh-squashed Gaussians the KL of the pre-tanh
    Gaussians is used: tanh is a bijection, so the KL is the same.) With a state-independent std this reduces
    to 0.5 * (pi(s) - pi(s~))^T Sigma^-1 (pi(s) - pi(s~)), the paper's deterministic form.
    """
    def divergence(params, obs, perturbed):
        mean, log_std = jax.tree.map(jax.lax.stop_gradient, distribution(params, obs))
        mean_p, log_std_p = distribution(params, perturbed)
        var, var_p = jnp.exp(2 * log_std), jnp.exp(2 * log_std_p)
        return (log_std_p - log_std + (var + (mean - mean_p) ** 2) / (2 * var_p) - 0.5).sum(-1)

    return divergence


def make_attack(name: str, model: AttackModel, config: AttackConfig, lower=None, upper=None,
                sigma_inv: jnp.ndarray | None = None):
    """The attack `name` as a pure function (params, obs (B, o), key) -> s~ (B, o).

    `params` is a dict with "actor", "critic" and, for robust_critic, "robust_critic" parameters.
    """
    config.validate()
    if name not in ATTACKS:
        raise ConfigError(f"unknown attack {name!r}; valid attacks: clean, {', '.join(ATTACKS)}")
    clip = (lambda x, obs: jnp.clip(x, *ball_bounds(obs, config.eps, lower, upper)))

    if name == "random":
        def attack(params, obs, key):
            return clip(obs + config.eps * jax.random.normal(key, obs.shape), obs)
    elif name == "random_uniform":
        def attack(params, obs, key):
            return clip(obs + jax.random.uniform(key, obs.shape, minval=-config.eps, maxval=config.eps), obs)
    elif name in ("critic", "robust_critic"):
        if name == "robust_critic" and model.robust_q is None:
            raise ConfigError("the robust_critic attack needs a fitted Q_R (see orad.robust_critic)")
        q, critic_key = (model.q, "critic") if name == "critic" else (model.robust_q, "robust_critic")

        def attack(params, obs, key):
            def objective(x):  # maximize -Q(s, pi(s~)): Q at the clean state, the actor sees s~
                return -q(params[critic_key], obs, model.actor(params["actor"], x)).sum()

            return pgd(objective, obs, key, config, lower, upper)
    else:  # actor
        divergence = model.action_divergence
        if divergence is None:
            base = squared_action_distance(sigma_inv)
            divergence = lambda p, s, x: base(model.actor, p, s, x)  # noqa: E731

        def attack(params, obs, key):
            return pgd(lambda x: divergence(params["actor"], obs, x).sum(), obs, key, config, lower, upper)

    return attack


def parse_attacks(text: str) -> tuple[str, ...]:
    """'clean,random,critic' -> names, checked; 'all' means clean and every attack."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if names == ("all",):
        return ("clean", *ATTACKS)
    bad = [n for n in names if n != "clean" and n not in ATTACKS]
    if bad or not names:
        raise ConfigError(f"unknown attack(s) {', '.join(bad) or '(none given)'}; valid: clean, {', '.join(ATTACKS)}")
    return names
