"""orad: Offline RL Attacks & Defenses.

The Python API mirrors the CLI:

    import orad
    result = orad.train(orad.TrainConfig(dataset="hopper-standin", steps=10_000, seeds=(0, 1)), out="runs/demo")
    policy = orad.load_policy("runs/demo")          # acts on raw observations
    scores = orad.evaluate(policy, episodes=10)     # raw and D4RL-normalized returns
    report = orad.attack_policy("policy.onnx", "hopper", dataset="hopper-medium-replay",   # another library's
                                attacks="clean,random,actor", eps=(0.05, 0.1))             # policy, attacked
    orad.export("runs/demo", "onnx", critic=True)   # runs/demo/export/policy.onnx, critic.onnx, obs_stats.json
"""

__version__ = "0.3.0"

_EXPORTS = {
    "TrainConfig": "orad.training",
    "train": "orad.training",
    "train_vmapped": "orad.training",
    "TD3BCConfig": "orad.algos.td3bc",
    "CQLConfig": "orad.algos.cql",
    "BCQConfig": "orad.algos.bcq",
    "DefenseConfig": "orad.defenses",
    "load_policy": "orad.policy",
    "Policy": "orad.policy",
    "evaluate": "orad.evaluation",
    "load_dataset": "orad.data.registry",
    "Dataset": "orad.data.dataset",
    "OradError": "orad.errors",
    "AttackConfig": "orad.attacks",
    "attack_policy": "orad.robustness",
    "TrackingConfig": "orad.tracking",
    "export": "orad.export",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):  # lazy: `import orad` stays fast (JAX and MuJoCo load only when used)
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'orad' has no attribute {name!r}")
