"""Defenses: smoothness regularizers fed by a training attack (the paper's Sec. 4.3 and Algorithm 1).

Every algorithm is a loop of policy evaluation (critic step, objective J(Q)) and policy improvement (actor
step, objective J(pi)) on mini-batches. A defense adds a regularizer to one of the two objectives; the
perturbed observations s~ come from a training attack applied to the replay samples with the networks as
they are at that step (no gradient flows into s~):

    critic defense   J(Q)  + lambda_Q  * E[(Q(s~, a) - Q(s, a))^2]     default training attack: critic
    actor defense    J(pi) + lambda_pi * E[(pi(s~) - pi(s))^2]          default training attack: actor
                     (actor_target="data": E[(pi(s~) - a)^2], pulling pi(s~) to the dataset action, the
                     variant in the authors' code)

For twin critics the critic term is applied to every critic (summed, like J(Q) itself); squared errors are
averaged over the batch and, for actions, over action dimensions (the MSE of the BC term). Clean and
perturbed rows go through the networks as one batch of 2B rows, so J and the regularizer share one forward
pass. Any attack that needs no environment can train: random, random_uniform, critic, actor.

An algorithm calls `perturb` to get s~ and `critic_terms` / `actor_terms` inside its loss functions; with
`kind="none"` both return the plain values and a zero penalty, so undefended training is the same code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from orad.attacks import AttackConfig, AttackModel, make_attack
from orad.errors import ConfigError
from orad.options import option

DEFENSES = ("none", "critic", "actor")
TRAINING_ATTACKS = ("random", "random_uniform", "critic", "actor")  # robust_critic needs the test env
DEFAULT_ATTACK = {"critic": "critic", "actor": "actor"}


@dataclass(frozen=True)
class DefenseConfig:
    """Which regularizer, how strong, and the training attack that makes its s~ (paper: PGD 5 x 0.01, eps 0.05)."""

    kind: str = option("none", "defense: none, critic (smooth Q around s) or actor (smooth pi around s)")
    attack: str = option("", "training attack: random, random_uniform, critic, actor (empty: critic for the "
                             "critic defense, actor for the actor defense)")
    lam: float = option(1.0, "regularizer weight lambda_Q or lambda_pi (paper searches 0.1, 0.5, 1, 5, 10)")
    eps: float = option(0.05, "L-inf radius of the training attack, normalized observation units")
    steps: int = option(5, "PGD steps of the training attack")
    step_size: float = option(0.01, "PGD step of the training attack")
    actor_target: str = option("clean", "actor defense pulls pi(s~) toward: clean (pi(s), the paper) or data "
                                        "(the dataset action, the authors' code)")

    @property
    def training_attack(self) -> str:
        return self.attack or DEFAULT_ATTACK.get(self.kind, "")

    def validate(self) -> DefenseConfig:
        if self.kind not in DEFENSES:
            raise ConfigError(f"unknown defense {self.kind!r}; valid defenses: {', '.join(DEFENSES)}")
        if self.kind == "none":
            return self
        if self.training_attack not in TRAINING_ATTACKS:
            hint = " (it needs rollouts in the test environment)" if self.training_attack == "robust_critic" else ""
            raise ConfigError(f"--defense-attack {self.training_attack!r} cannot train a defense{hint}; "
                              f"valid training attacks: {', '.join(TRAINING_ATTACKS)}")
        if not isinstance(self.lam, (int, float)) or not self.lam >= 0 or self.lam == float("inf"):
            raise ConfigError(f"--lam must be a non-negative number (got {self.lam!r})")
        if self.actor_target not in ("clean", "data"):
            raise ConfigError(f"--defense-actor-target must be clean or data (got {self.actor_target!r})")
        for name, value in (("eps", self.eps), ("step-size", self.step_size)):
            if not isinstance(value, (int, float)) or not value >= 0 or value == float("inf"):
                raise ConfigError(f"--defense-{name} must be a non-negative number (got {value!r})")
        if not isinstance(self.steps, int) or self.steps < 0:
            raise ConfigError(f"--defense-steps must be a non-negative integer (got {self.steps!r})")
        return self

    @property
    def attack_config(self) -> AttackConfig:
        return AttackConfig(eps=self.eps, steps=self.steps, step_size=self.step_size)


class Defense(NamedTuple):
    """A defense ready for an algorithm's update; `perturb(state, obs, key) -> s~` (no gradient)."""

    kind: str
    lam: float
    actor_target: str
    perturb: Callable[[Any, jnp.ndarray, jax.Array], jnp.ndarray] | None


NO_DEFENSE = Defense("none", 0.0, "clean", None)


def make_defense(config: DefenseConfig, algo, algo_config, lower=None, upper=None) -> Defense:
    """The defense for `algo`: its training attack runs on the algorithm's own actor and first critic, with
    perturbed observations kept inside the training data's (normalized) range [lower, upper]."""
    config.validate()
    if config.kind == "none":
        return NO_DEFENSE
    model = AttackModel(actor=lambda p, obs: algo.attack_actor(algo_config, p, obs),
                        q=lambda p, obs, a: algo.q_value(algo_config, p, obs, a))
    attack = make_attack(config.training_attack, model, config.attack_config, lower, upper)

    def perturb(state, obs, key):
        params = {"actor": algo.actor_params(state), "critic": algo.critic_params(state)}
        return jax.lax.stop_gradient(attack(jax.lax.stop_gradient(params), obs, key))

    return Defense(config.kind, float(config.lam), config.actor_target, perturb)


def critic_perturbation(defense: Defense, state, obs: jnp.ndarray, key: jax.Array) -> jnp.ndarray | None:
    """s~ for a critic step (None unless the critic defense is on)."""
    return defense.perturb(state, obs, key) if defense.kind == "critic" else None


def actor_perturbation(defense: Defense, state, obs: jnp.ndarray, key: jax.Array) -> jnp.ndarray | None:
    """s~ for an actor step (None unless the actor defense is on)."""
    return defense.perturb(state, obs, key) if defense.kind == "actor" else None


def critic_terms(defense: Defense, q_fn, obs, action, perturbed):
    """(Q(s, a), lambda_Q * sum_i E[(Q_i(s~, a) - Q_i(s, a))^2]) with `q_fn(obs, action) -> (num, B)`."""
    if perturbed is None:
        return q_fn(obs, action), jnp.zeros(())
    q = q_fn(jnp.concatenate([obs, perturbed]), jnp.concatenate([action, action]))
    q_clean, q_perturbed = jnp.split(q, 2, axis=-1)
    return q_clean, defense.lam * ((q_perturbed - q_clean) ** 2).mean(axis=-1).sum()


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
    target = data_action if defense.actor_target == "data" else action_of(out_clean)
    return out_clean, defense.lam * ((pi_perturbed - target) ** 2).mean()


def update_metrics(defense: Defense, critic_steps: list[dict], actor_step: dict) -> dict:
    """One update's metrics: critic-step metrics averaged, the actor step's as they are, and the active
    defense's penalty (from `critic_penalty` / `actor_penalty`) as `defense_penalty`."""
    metrics = {k: jnp.mean(jnp.stack([m[k] for m in critic_steps])) for k in critic_steps[0]}
    metrics.update(actor_step)
    critic_penalty, actor_penalty = metrics.pop("critic_penalty"), metrics.pop("actor_penalty")
    metrics["defense_penalty"] = critic_penalty if defense.kind == "critic" else actor_penalty
    return metrics
