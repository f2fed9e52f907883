"""The robust critic attack: the critic attack against Q_R, a critic of the policy fitted on its own test
rollouts with an action-smoothness term (orad.robust_critic), so it prices what the policy really does.
Q_R is the attack's auxiliary model: fitted once per policy and cached in the run directory."""

from __future__ import annotations

from orad.attacks.common import Attack, Auxiliary
from orad.attacks.critic import lowest_q


def _fit(policy, run_dir, config, seed=0, log=lambda _: None):
    from orad.robust_critic import robust_critic_params

    return robust_critic_params(policy, run_dir, config, seed=seed, log=log)


def _model_fn(config):
    from orad.robust_critic import robust_q

    return robust_q(config)


def _describe(info: dict, seeds) -> dict:
    """How well Q_R was fitted, per seed: the TD error and the action-smoothness term of L_R, first and last
    chunk."""
    return {"config": info["config"], "fit_version": info.get("fit_version", 1), "per_seed": [
        {"seed": s, "td_error_first": td[0], "td_error_last": td[-1], "relative_td_error_last": rel[-1],
         "smoothness_first": sm[0], "smoothness_last": sm[-1]}
        for s, td, rel, sm in zip(seeds, info["td_error_per_chunk"], info["relative_td_error_per_chunk"],
                                  info["smoothness_per_chunk"])]}


def _settings():
    from orad.robust_critic import RobustCriticConfig

    return RobustCriticConfig


Q_R = Auxiliary(name="robust_critic", protocol_key="q_r", settings=_settings, flag_prefix="rc", fit=_fit, model_fn=_model_fn,
                describe=_describe, protocol=lambda config: config.key(), summary=lambda config: config.summary())

ROBUST_CRITIC = Attack("robust_critic", "the critic attack against Q_R, fitted on the policy's own test rollouts "
                       "(cached in RUN_DIR)", lowest_q(lambda model: model.robust_q, "robust_critic"),
                       trains_defense=False, auxiliary=Q_R)
