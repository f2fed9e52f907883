"""Defenses: smoothness regularizers fed by a training attack (the paper's Sec. 4.3 and Algorithm 1).

Every algorithm is a loop of policy evaluation (critic step, objective J(Q)) and policy improvement (actor
step, objective J(pi)) on mini-batches. A defense adds a regularizer to one of the two objectives; the
perturbed observations s~ come from a training attack applied to the replay samples with the networks as
they are at that step (no gradient flows into s~):

    critic defense   J(Q)  + lambda_Q  * E[(Q(s~, a) - Q(s, a))^2]     default training attack: critic
    actor defense    J(pi) + lambda_pi * E[(pi(s~) - pi(s))^2]          default training attack: actor
                     (actor_target="data": E[(pi(s~) - a)^2], pulling pi(s~) to the dataset action, the
                     variant in the authors' code)

Where the paper is silent, the defaults follow the authors' code (docs/FIDELITY.md; the other choice stays an
option, and run.json records which a run used):
  - twin critics: the critic term is the MEAN over the critics of E[(Q_i(s~, a) - Q_i(s, a))^2]
    (`critic_reduce="sum"`: summed, orad <= 0.2, which doubles the effective lambda);
  - the clean side is a fixed target: no gradient flows through Q(s, a) or pi(s) in the regularizer, only
    through the perturbed side (`clean_target="through"`: both sides move, orad <= 0.2);
  - the actor attack that trains a defense maximizes the algorithm's own divergence (the Gaussian KL for
    CQL, as at evaluation; `actor_divergence="squared_distance"`: the squared action distance, orad <= 0.2).
Squared errors are averaged over the batch and, for actions, over action dimensions (the MSE of the BC term).
Clean and perturbed rows go through the networks as one batch of 2B rows, so J and the regularizer share one
forward pass. Any attack that needs no environment can train: random, random_uniform, critic, actor.

An algorithm calls `perturb` to get s~ and `critic_terms` / `actor_terms` inside its loss functions; with
`kind="none"` both return the plain values and a zero penalty, so undefended training is the same code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from orad.attacks import REGISTRY, TRAINING_ATTACKS, AttackConfig, make_attack
from orad.errors import ConfigError
from orad.options import option

DEFENSES = ("none", "critic", "actor")
DEFAULT_ATTACK = {"critic": "critic", "actor": "actor"}
# The conventions orad <= 0.2 used (before they were made the authors' code's): a run.json or a results store
# written then lacks these fields, and they are read back as these values, never as today's defaults.
CONVENTIONS = {"critic_reduce": ("mean", "sum"), "clean_target": ("fixed", "through"),
               "actor_divergence": ("auto", "squared_distance")}  # field: (default, alternative)
LEGACY_CONVENTIONS = {"critic_reduce": "sum", "clean_target": "through", "actor_divergence": "squared_distance"}


@dataclass(frozen=True)
class DefenseConfig:
    """Which regularizer, how strong, and the training attack that makes its s~ (paper: PGD 5 x 0.01, eps 0.05)."""

    kind: str = option("none", "defense: none, critic (smooth Q around s) or actor (smooth pi around s)")
    attack: str = option("", f"training attack: {', '.join(TRAINING_ATTACKS)} (empty: critic for the critic "
                             "defense, actor for the actor defense)")
    lam: float = option(1.0, "regularizer weight lambda_Q or lambda_pi (paper searches 0.1, 0.5, 1, 5, 10)")
    eps: float = option(0.05, "L-inf radius of the training attack, normalized observation units")
    steps: int = option(5, "PGD steps of the training attack")
    step_size: float = option(0.01, "PGD step of the training attack")
    actor_target: str = option("clean", "actor defense pulls pi(s~) toward: clean (pi(s), the paper) or data "
                                        "(the dataset action, the authors' code)")
    critic_reduce: str = option("mean", "critic defense over twin critics: mean (the authors' code) or sum "
                                        "(orad <= 0.2; doubles the effective lambda)")
    clean_target: str = option("fixed", "the clean side Q(s, a) / pi(s) of the regularizer: fixed (no gradient, "
                                        "the authors' code) or through (gradient through both sides, orad <= 0.2)")
    actor_divergence: str = option("auto", "actor training attack maximizes: auto (the algorithm's own: the KL "
                                           "for CQL's Gaussian actor, as at evaluation) or squared_distance")

    @property
    def training_attack(self) -> str:
        return self.attack or DEFAULT_ATTACK.get(self.kind, "")

    def validate(self) -> DefenseConfig:
        if self.kind not in DEFENSES:
            raise ConfigError(f"unknown defense {self.kind!r}; valid defenses: {', '.join(DEFENSES)}")
        if self.kind == "none":
            return self
        if self.training_attack not in TRAINING_ATTACKS:
            needs = REGISTRY[self.training_attack].auxiliary if self.training_attack in REGISTRY else None
            hint = " (it needs rollouts in the test environment)" if needs else ""
            raise ConfigError(f"--defense-attack {self.training_attack!r} cannot train a defense{hint}; "
                              f"valid training attacks: {', '.join(TRAINING_ATTACKS)}")
        if not isinstance(self.lam, (int, float)) or not self.lam >= 0 or self.lam == float("inf"):
            raise ConfigError(f"--lam must be a non-negative number (got {self.lam!r})")
        if self.actor_target not in ("clean", "data"):
            raise ConfigError(f"--defense-actor-target must be clean or data (got {self.actor_target!r})")
        for name, allowed in CONVENTIONS.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"--defense-{name.replace('_', '-')} must be {' or '.join(allowed)} "
                                  f"(got {getattr(self, name)!r})")
        for name, value in (("eps", self.eps), ("step-size", self.step_size)):
            if not isinstance(value, (int, float)) or not value >= 0 or value == float("inf"):
                raise ConfigError(f"--defense-{name} must be a non-negative number (got {value!r})")
        if not isinstance(self.steps, int) or self.steps < 0:
            raise ConfigError(f"--defense-steps must be a non-negative integer (got {self.steps!r})")
        return self

    @property
    def attack_config(self) -> AttackConfig:
        return AttackConfig(eps=self.eps, steps=self.steps, step_size=self.step_size)


def upgrade_legacy(defense: dict) -> dict:
    """A DefenseConfig's JSON as orad <= 0.2 wrote it (no convention fields), with the conventions it used."""
    return {**LEGACY_CONVENTIONS, **defense}


class Defense(NamedTuple):
    """A defense ready for an algorithm's update; `perturb(state, obs, key) -> s~` (no gradient)."""

    kind: str
    lam: float
    actor_target: str
    perturb: Callable[[Any, jnp.ndarray, jax.Array], jnp.ndarray] | None
    critic_reduce: str = "mean"
    clean_target: str = "fixed"


NO_DEFENSE = Defense("none", 0.0, "clean", None)


def make_defense(config: DefenseConfig, algo, algo_config, lower=None, upper=None) -> Defense:
    """The defense for `algo`: its training attack runs on the algorithm's own actor and first critic, with
    perturbed observations kept inside the training data's (normalized) range [lower, upper]."""
    config.validate()
    if config.kind == "none":
        return NO_DEFENSE
    model = algo.attack_model(algo_config)
    if config.actor_divergence == "squared_distance":  # orad <= 0.2 trained every actor defense this way
        model = model._replace(action_divergence=None)
    attack = make_attack(config.training_attack, model, config.attack_config, lower, upper)

    def perturb(state, obs, key):
        params = {"actor": algo.actor_params(state), "critic": algo.critic_params(state)}
        return jax.lax.stop_gradient(attack(jax.lax.stop_gradient(params), obs, key))

    return Defense(config.kind, float(config.lam), config.actor_target, perturb, config.critic_reduce,
                   config.clean_target)


def critic_perturbation(defense: Defense, state, obs: jnp.ndarray, key: jax.Array) -> jnp.ndarray | None:
    """s~ for a critic step (None unless the critic defense is on)."""
    return defense.perturb(state, obs, key) if defense.kind == "critic" else None


def actor_perturbation(defense: Defense, state, obs: jnp.ndarray, key: jax.Array) -> jnp.ndarray | None:
    """s~ for an actor step (None unless the actor defense is on)."""
    return defense.perturb(state, obs, key) if defense.kind == "actor" else None


def _anchor(defense: Defense, clean):
    """The clean side of a regularizer: a fixed target, or (clean_target="through") a term with a gradient."""
    return jax.tree.map(jax.lax.stop_gradient, clean) if defense.clean_target == "fixed" else clean


def critic_terms(defense: Defense, q_fn, obs, action, perturbed):
    """(Q(s, a), lambda_Q * mean_i E[(Q_i(s~, a) - Q_i(s, a))^2]) with `q_fn(obs, action) -> (num, B)`
    (sum over i with critic_reduce="sum"). The returned Q(s, a) keeps its gradient for J(Q)."""
    if perturbed is None:
        return q_fn(obs, action), jnp.zeros(())
    q = q_fn(jnp.concatenate([obs, perturbed]), jnp.concatenate([action, action]))
    q_clean, q_perturbed = jnp.split(q, 2, axis=-1)
    per_critic = ((q_perturbed - _anchor(defense, q_clean)) ** 2).mean(axis=-1)
    reduced = per_critic.sum() if defense.critic_reduce == "sum" else per_critic.mean()
    return q_clean, defense.lam * reduced


def actor_terms(defense: Defense, net_fn, obs, perturbed, data_action, action_of=lambda out: out):
    """(net(s), lambda_pi * E[(pi(s~) - target)^2]); target is pi(s) or the data action a.

    `net_fn(obs)` is the actor network (any pytree of (B, ...) outputs) and `action_of(output)` its
    deterministic action (the identity for TD3+BC, tanh(mean) for a Gaussian actor).
    """
    if perturbed is None:
        return net_fn(obs), jnp.zeros(())
    out = net_fn(jnp.concatenate([obs, perturbed]))
    out_clean = jax.tree.map(lambda x: x[: obs.shape[0]], out)
    pi_perturbed = action_of(jax.tree.map(lambda x: x[obs.shape[0]:], out))
    target = data_action if defense.actor_target == "data" else _anchor(defense, action_of(out_clean))
    return out_clean, defense.lam * ((pi_perturbed - target) ** 2).mean()


def update_metrics(defense: Defense, critic_steps: list[dict], actor_step: dict) -> dict:
    """One update's metrics: critic-step metrics averaged, the actor step's as they are, and the active
    defense's penalty (from `critic_penalty` / `actor_penalty`) as `defense_penalty`."""
    metrics = {k: jnp.mean(jnp.stack([m[k] for m in critic_steps])) for k in critic_steps[0]}
    metrics.update(actor_step)
    critic_penalty, actor_penalty = metrics.pop("critic_penalty"), metrics.pop("actor_penalty")
    metrics["defense_penalty"] = critic_penalty if defense.kind == "critic" else actor_penalty
    return metrics
