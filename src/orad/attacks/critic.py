"""The critic attack: s~ = argmin over the ball of Q(s, pi(s~)), Q the policy's own first critic at the clean
state; the actor sees s~. PGD on -Q."""

from __future__ import annotations

from orad.attacks.common import Attack, pgd


def lowest_q(q, critic_key: str):
    """The builder of an attack that lowers q(params[critic_key], s, pi(s~)) (the critic and robust critic)."""
    def build(model, config, lower=None, upper=None, **_):
        q_fn = q(model)

        def attack(params, obs, key):
            def objective(x):  # maximize -Q(s, pi(s~)): Q at the clean state, the actor sees s~
                return -q_fn(params[critic_key], obs, model.actor(params["actor"], x)).sum()

            return pgd(objective, obs, key, config, lower, upper)

        return attack

    return build


CRITIC = Attack("critic", "argmin over the ball of Q(s, pi(s~)), the policy's own first critic",
                lowest_q(lambda model: model.q, "critic"), needs_critic=True)
