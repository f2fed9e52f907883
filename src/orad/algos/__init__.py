"""The registry of offline RL algorithms.

An algorithm is a module of pure functions over its own state pytree; `Algorithm` names them so the training
loop, checkpoints, defenses, attacks and evaluation can treat every algorithm alike. Adding one is a new module
and an entry here.

Each `update` is one round of the paper's Algorithm 1: policy evaluation (critic steps, J(Q)) and policy
improvement (actor step, J(pi)) on fresh mini-batches, with the `Defense` (defenses.py) added to the
objective it regularizes. The training loop (training.py) scans it and vmaps it over seeds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from orad.algos import bcq, cql, td3bc
from orad.errors import ConfigError


@dataclass(frozen=True)
class Algorithm:
    name: str
    title: str
    config_cls: type
    init: Callable[..., Any]  # (config, key, obs_dim, act_dim) -> state
    update: Callable[..., Any]  # (config, state, data: Transition, defense) -> (state, metrics); pure, jittable
    act: Callable[..., Any]  # (config, actor_params, normalized_obs, key) -> action (how the policy acts)
    attack_actor: Callable[..., Any]  # (config, actor_params, normalized_obs) -> action; differentiable
    actor_params: Callable[[Any], Any]  # state -> the parameters `act` and `attack_actor` need
    critic_params: Callable[[Any], Any]  # state -> the parameters `q_value` needs
    q_value: Callable[..., Any]  # (config, critic_params, normalized_obs, action) -> Q (B,); what attacks target
    steps_per_update: Callable[[Any], int]  # gradient (critic) steps one `update` call performs
    # (config, actor_params, normalized_obs) -> (mean, log_std) for Gaussian actors; None for deterministic ones
    action_distribution: Callable[..., Any] | None = None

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
        return AttackModel(actor=lambda p, obs: self.attack_actor(config, p, obs),
                           q=lambda p, obs, a: self.q_value(config, p, obs, a), robust_q=robust_q,
                           action_divergence=divergence)


def _register(module, name: str, title: str) -> Algorithm:
    return Algorithm(name=name, title=title, config_cls=module.CONFIG, init=module.init, update=module.update,
                     act=module.act, attack_actor=module.attack_actor, actor_params=module.actor_params,
                     critic_params=module.critic_params, q_value=module.q_value,
                     steps_per_update=module.steps_per_update,
                     action_distribution=getattr(module, "action_distribution", None))


ALGORITHMS: dict[str, Algorithm] = {
    "td3bc": _register(td3bc, "td3bc", "TD3+BC"),
    "cql": _register(cql, "cql", "CQL"),
    "bcq": _register(bcq, "bcq", "BCQ"),
}


def get_algorithm(name: str) -> Algorithm:
    key = name.strip().lower().replace("+", "").replace("-", "").replace("_", "")
    if key not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}; valid algorithms: {', '.join(sorted(ALGORITHMS))}")
    return ALGORITHMS[key]
