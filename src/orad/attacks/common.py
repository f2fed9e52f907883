"""What every attack shares: the eps-ball and its PGD, the networks' functions an attack sees, the
divergences of the actor attack, and the registry entry (`Attack`) each attack file defines.

Threat model: the attacker replaces the observation s by s~ in B(s, eps) = {x : ||x - s||_inf <= eps}, where
s is the *normalized* observation the networks see (dataset mean/std), so in raw units the ball has radius
eps * std per dimension (as in the authors' code and RORL). Optionally the ball is intersected with the
training data's observation range (the authors clip perturbed states to it); the box always keeps s itself.

PGD (Madry et al.): random start U(-eps, eps), `steps` sign-gradient steps of `step_size`, projection onto
the ball (and range) after every step. Paper defaults: eps 0.05, 5 steps, step 0.01.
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


@dataclass(frozen=True)
class AttackConfig:
    """The eps-ball and the PGD that searches it."""

    eps: float = option(0.05, "L-inf radius in normalized observation units (raw radius eps * std)")
    steps: int = option(5, "PGD steps (for a sampling attack: the rounds of candidates)")
    step_size: float = option(0.01, "PGD step (sign of the gradient times this)")
    clip_to_data_range: bool = option(True, "also keep s~ inside the training data's observation range")
    threat_model: str = option("linf", "linf (the paper's ball, normalized units), linf_raw (raw units) or "
                               "gaussian_raw (DMBP's noise eps * N(0, I), raw units); see attacks/threat.py")

    def validate(self) -> AttackConfig:
        from orad.attacks.threat import check

        check(self.threat_model)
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
    q: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray] | None  # (critic params, obs, action) -> Q (B,); None:
    # a policy imported without a critic
    robust_q: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray] | None = None  # Q_R, when fitted
    action_divergence: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray] | None = None  # (actor p, s, s~)
    differentiable: bool = True  # False: a black-box policy (numpy callbacks); only gradient-free attacks


# An attack as a pure function: (params {"actor", "critic", and its auxiliary's name}, obs (B, o), key) -> s~
AttackFn = Callable[[dict, jnp.ndarray, jax.Array], jnp.ndarray]


class Auxiliary(NamedTuple):
    """A model an attack needs beyond the policy's own networks, fitted once per policy and cached (Q_R).

    `fit(policy, run_dir, config, seed, log) -> (params with a leading seed axis, info)`; `model_fn(config)` is
    the pure function the attack calls as `AttackModel.robust_q`; `describe(info, seeds)` is the fit's record
    for `orad attack --json`; `protocol(config)` names the fit in the results store (another fit means
    evaluating again) and `summary(config)` says it in words for a report's protocol line. Its settings are the dataclass `settings()` returns (a function, so the module that
    defines them is imported on use), given on the command line as --{flag_prefix}-FIELD."""

    name: str  # the key of its parameters in the attack's params
    protocol_key: str  # the key naming its fit in a stored evaluation protocol
    settings: Callable[[], type]
    flag_prefix: str
    fit: Callable[..., tuple[Any, dict]]
    model_fn: Callable[[Any], Callable]
    describe: Callable[[dict, tuple], dict]
    protocol: Callable[[Any], str]
    summary: Callable[[Any], str]


@dataclass(frozen=True)
class Attack:
    """A registry entry: how the attack is built and what it needs."""

    name: str
    summary: str  # one line for --help
    build: Callable[..., AttackFn]  # (model, config, lower, upper, **options) -> AttackFn
    trains_defense: bool = True  # needs only the networks, so a defense can be trained against it
    auxiliary: Auxiliary | None = None
    needs_gradient: bool = True  # False: works on policies orad cannot differentiate
    needs_critic: bool = False  # queries the policy's own Q (an imported policy may come without one)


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
    """Maximize `objective` (a scalar: the sum of per-sample terms) over the ball around each row of `obs`,
    from a uniform random start in the ball (as the authors' code)."""
    lo, hi = ball_bounds(obs, config.eps, lower, upper)
    x = jnp.clip(obs + jax.random.uniform(key, obs.shape, minval=-config.eps, maxval=config.eps), lo, hi)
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


def action_divergence(model: AttackModel, sigma_inv: jnp.ndarray | None = None):
    """(actor params, s, s~) -> D(pi(.|s), pi(.|s~)) per row: the model's own divergence (the Gaussian KL of a
    Gaussian actor), else the squared action distance."""
    if model.action_divergence is not None:
        return model.action_divergence
    base = squared_action_distance(sigma_inv)
    return lambda params, obs, perturbed: base(model.actor, params, obs, perturbed)
