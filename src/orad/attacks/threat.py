"""Threat models: which set of observations the attacker may choose from, so orad's numbers can be set beside
tables of papers that use another one. Each evaluation records its threat model.

    linf          the paper's: ||s~ - s||_inf <= eps in normalized units (raw radius eps * std per dimension)
    linf_raw      ||s~ - s||_inf <= eps in raw observation units (SA-DDPG's and RORL's MuJoCo tables)
    gaussian_raw  s~ = s + eps * N(0, I) in raw units, unbounded (DMBP's `noise_scale * randn`, scales 0-0.15);
                  noise, not an adversary: only the random attack

An attack is written once, for an L-inf ball of radius eps around its input. `linf_raw` is that ball in other
coordinates: the attack sees z = s_norm * std (= raw obs - mean), and the networks it queries take z / std, so a
ball of eps in z is a ball of eps in raw units. The ball check of the evaluation holds in z as well.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from orad.attacks.common import AttackModel
from orad.errors import ConfigError

THREAT_MODELS = {
    "linf": "L-inf ball of eps in normalized observation units (the paper's)",
    "linf_raw": "L-inf ball of eps in raw observation units",
    "gaussian_raw": "Gaussian noise eps * N(0, I) in raw units, unbounded (DMBP); random attack only",
}
BALL_FREE = ("gaussian_raw",)  # threat models with no eps-ball to check


def check(threat_model: str, attack: str | None = None) -> None:
    if threat_model not in THREAT_MODELS:
        raise ConfigError(f"unknown threat model {threat_model!r}; valid: {', '.join(THREAT_MODELS)}")
    if threat_model == "gaussian_raw" and attack not in (None, "clean", "random"):
        raise ConfigError(f"the gaussian_raw threat model is observation noise, not an adversary: it runs the "
                          f"random attack only (got {attack})")


def coordinate_scale(threat_model: str, obs_std) -> jnp.ndarray | float:
    """z = s_norm * scale: the coordinates in which the threat model's set is an L-inf ball (or where its noise
    is isotropic)."""
    return 1.0 if threat_model == "linf" else jnp.asarray(obs_std)


def in_coordinates(model: AttackModel, scale) -> AttackModel:
    """The same networks as functions of z = s_norm * scale (the attack's coordinates)."""
    if isinstance(scale, float) and scale == 1.0:
        return model
    to_norm = lambda z: z / scale  # noqa: E731
    divergence = model.action_divergence
    return model._replace(
        actor=lambda p, z: model.actor(p, to_norm(z)),
        q=None if model.q is None else (lambda p, z, a: model.q(p, to_norm(z), a)),
        robust_q=None if model.robust_q is None else (lambda p, z, a: model.robust_q(p, to_norm(z), a)),
        action_divergence=None if divergence is None else (lambda p, z, z2: divergence(p, to_norm(z), to_norm(z2))),
    )


def gaussian_noise(eps: float):
    """DMBP's noise: z + eps * N(0, I), with z in raw units (minus the mean); no clipping."""
    def attack(params, z, key):
        return z + eps * jax.random.normal(key, z.shape)

    return attack
