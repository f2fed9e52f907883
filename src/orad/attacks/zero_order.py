"""Zero-order attacks (the sampling attacks of RORL and DMBP): draw SAMPLES candidates uniformly in the eps-ball
(intersected with the data's range) and keep, per state, the one worst for the policy, by the critic
(zero_order_critic: lowest Q(s, pi(s~))), by the attacker's own critic (zero_order_robust_critic: lowest
Q_R(s, pi(s~)), the robust critic attack with a sampling search) or by the action change (zero_order_actor:
largest D(pi(.|s), pi(.|s~)), the actor attack's divergence). No gradient of the policy or the critic is taken,
so they also attack policies orad cannot differentiate (black boxes), and they bound what a gradient attack
should at least find.

orad's choice: SAMPLES = 32 candidates per state and step (RORL's and DMBP's codes sample a few tens).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from orad.attacks.common import Attack, action_divergence, ball_bounds
from orad.attacks.robust_critic import Q_R

SAMPLES = 32


def _worst_of_samples(harm):
    """The builder of an attack keeping the candidate with the largest harm(model, params, s, s~) (B,)."""
    def build(model, config, lower=None, upper=None, sigma_inv=None, **_):
        def attack(params, obs, key):
            lo, hi = ball_bounds(obs, config.eps, lower, upper)
            noise = jax.random.uniform(key, (SAMPLES, *obs.shape), minval=-config.eps, maxval=config.eps)
            candidates = jnp.clip(obs + noise, lo, hi)  # (SAMPLES, B, o)
            scores = jax.vmap(lambda x: harm(model, params, obs, x, sigma_inv))(candidates)  # (SAMPLES, B)
            worst = jnp.argmax(scores, axis=0)
            return jnp.take_along_axis(candidates, worst[None, :, None], axis=0)[0]

        return attack

    return build


def _lower_q(model, params, obs, perturbed, sigma_inv):
    return -model.q(params["critic"], obs, model.actor(params["actor"], perturbed))


def _lower_robust_q(model, params, obs, perturbed, sigma_inv):
    return -model.robust_q(params[Q_R.name], obs, model.actor(params["actor"], perturbed))


def _action_change(model, params, obs, perturbed, sigma_inv):
    return action_divergence(model, sigma_inv)(params["actor"], obs, perturbed)


ZERO_ORDER_CRITIC = Attack("zero_order_critic", f"the lowest Q(s, pi(s~)) of {SAMPLES} uniform samples of the ball "
                           "(no gradient)", _worst_of_samples(_lower_q), needs_gradient=False, needs_critic=True)
ZERO_ORDER_ROBUST_CRITIC = Attack("zero_order_robust_critic", f"the lowest Q_R(s, pi(s~)) of {SAMPLES} uniform samples "
                                  "of the ball (no gradient; Q_R as the robust critic attack's)",
                                  _worst_of_samples(_lower_robust_q), trains_defense=False, auxiliary=Q_R,
                                  needs_gradient=False)
ZERO_ORDER_ACTOR = Attack("zero_order_actor", f"the largest action divergence of {SAMPLES} uniform samples of the "
                          "ball (no gradient)", _worst_of_samples(_action_change), needs_gradient=False)
