"""Observation attacks (the paper's Sec. 4.2), one file per attack, and their registry.

An attack is a pure function `attack(params, obs, key) -> perturbed obs` on a batch (B, obs_dim), built from an
`AttackModel` (the networks' apply functions), so it works for any algorithm that supplies them, and can be
vmapped over seeds (params with a leading axis) and jitted. Every attack keeps s~ in the eps-ball
(common.ball_bounds), which evaluation checks at every step.

    random          s~ = s + N(0, eps), clipped to the ball                  random_noise.py
    random_uniform  s~ = s + U(-eps, eps)                                     random_noise.py
    critic          s~ = argmin_B Q(s, pi(s~))     (first critic)             critic.py
    robust_critic   s~ = argmin_B Q_R(s, pi(s~))   (Q_R: an auxiliary model)  robust_critic.py
    actor           s~ = argmax_B D(pi(.|s), pi(.|s~))   (MAD)                actor.py
    zero_order_*    the worst of uniform samples of B, by Q, Q_R or D (RORL)  zero_order.py

BCQ selects actions by a sampled argmax, which has no gradient; its gradient attacks differentiate the
surrogate pi~(s) = a0 + xi(s, a0), a0 = decoder(s, z = 0). Adding an attack is a new file defining an `Attack`
and its entry in REGISTRY below (docs/EXTENDING.md).
"""

from __future__ import annotations

import jax.numpy as jnp

from orad.attacks.actor import ACTOR
from orad.attacks.common import (Attack, AttackConfig, AttackModel, Auxiliary, ball_bounds, gaussian_kl, pgd,
                                 squared_action_distance)
from orad.attacks.critic import CRITIC
from orad.attacks.random_noise import RANDOM, RANDOM_UNIFORM
from orad.attacks.robust_critic import ROBUST_CRITIC
from orad.attacks.zero_order import ZERO_ORDER_ACTOR, ZERO_ORDER_CRITIC, ZERO_ORDER_ROBUST_CRITIC
from orad.errors import ConfigError

REGISTRY: dict[str, Attack] = {a.name: a for a in (RANDOM, RANDOM_UNIFORM, CRITIC, ROBUST_CRITIC, ACTOR,
                                                   ZERO_ORDER_CRITIC, ZERO_ORDER_ROBUST_CRITIC, ZERO_ORDER_ACTOR)}
ATTACKS = tuple(REGISTRY)  # the paper's order (random, critic, robust critic, actor), then orad's additions
TRAINING_ATTACKS = tuple(name for name, attack in REGISTRY.items() if attack.trains_defense)
AUXILIARIES = {a.auxiliary.name: a.auxiliary for a in REGISTRY.values() if a.auxiliary is not None}

__all__ = ["ATTACKS", "AUXILIARIES", "REGISTRY", "TRAINING_ATTACKS", "Attack", "AttackConfig", "AttackModel",
           "Auxiliary", "ball_bounds", "gaussian_kl", "check_supported", "get_attack", "make_attack", "parse_attacks", "pgd",
           "squared_action_distance"]


def get_attack(name: str) -> Attack:
    if name not in REGISTRY:
        raise ConfigError(f"unknown attack {name!r}; valid attacks: clean, {', '.join(ATTACKS)}")
    return REGISTRY[name]


def make_attack(name: str, model: AttackModel, config: AttackConfig, lower=None, upper=None,
                sigma_inv: jnp.ndarray | None = None):
    """The attack `name` as a pure function (params, obs (B, o), key) -> s~ (B, o).

    `params` is a dict with "actor", "critic" and, for an attack with an auxiliary model, that model's
    parameters under its name (Q_R: "robust_critic")."""
    config.validate()
    attack = get_attack(name)
    check_supported((name,), model)
    if attack.auxiliary is not None and model.robust_q is None:
        raise ConfigError(f"the {name} attack needs its fitted {attack.auxiliary.name} model (see orad.robust_critic)")
    return attack.build(model, config, lower, upper, sigma_inv=sigma_inv)


def check_supported(names, model: AttackModel) -> None:
    """Refuse, naming what is missing, an attack the policy's model cannot run (before any rollout)."""
    for name in names:
        if name == "clean":
            continue
        attack = get_attack(name)
        if attack.needs_critic and model.q is None:
            raise ConfigError(f"the {name} attack needs the policy's critic Q(s, a), and this policy has none "
                              "(give --critic FILE.onnx, or q= to orad.attack_policy)")
        if attack.needs_gradient and not model.differentiable:
            free = ", ".join(n for n, a in REGISTRY.items() if not a.needs_gradient)
            raise ConfigError(f"the {name} attack differentiates through the policy, and this policy is a black "
                              f"box (a numpy callable); attacks that need no gradient: {free}")


def parse_attacks(text: str) -> tuple[str, ...]:
    """'clean,random,critic' -> names, checked; 'all' means clean and every attack."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if names == ("all",):
        return ("clean", *ATTACKS)
    bad = [n for n in names if n != "clean" and n not in REGISTRY]
    if bad or not names:
        raise ConfigError(f"unknown attack(s) {', '.join(bad) or '(none given)'}; valid: clean, {', '.join(ATTACKS)}")
    return names
