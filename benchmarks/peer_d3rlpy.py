"""d3rlpy's updates/s on the same data and batch size (run inside .venv-d3rlpy, see benchmarks/README.md).

    --algo td3bc | cql | bcq | iql

Prints one JSON line: {"peer": "d3rlpy", "version": ..., "updates_per_s": ...}. The timed part is
`fit(n_steps=N)` after a warm-up fit, with logging and saving turned off: what a user of d3rlpy gets.
Settings: batch 256 and Adam 3e-4 as orad's runs; CQL with a fixed conservative weight 5 (alpha_learning_rate
0: Lagrange off, as orad's default) and 10 sampled actions; BCQ with 10 candidates (as orad; d3rlpy's
default is 100) and the VAE at d3rlpy's default size; IQL with expectile 0.7, weight temperature 3 and
max weight 100 (as orad). One d3rlpy step updates the critics once.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", required=True, help=".npz with observations, actions, rewards, terminals, timeouts")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--algo", choices=("td3bc", "cql", "bcq", "iql"), default="td3bc")
    args = parser.parse_args()

    import d3rlpy
    import torch

    torch.set_num_threads(args.threads)
    data = np.load(args.data)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=data["observations"], actions=data["actions"], rewards=data["rewards"],
        terminals=data["terminals"].astype(np.float32), timeouts=data["timeouts"].astype(np.float32),
    )
    if args.algo == "td3bc":
        config = d3rlpy.algos.TD3PlusBCConfig(batch_size=256, actor_learning_rate=3e-4, critic_learning_rate=3e-4,
                                              alpha=2.5, update_actor_interval=2)
    elif args.algo == "cql":
        config = d3rlpy.algos.CQLConfig(batch_size=256, actor_learning_rate=3e-4, critic_learning_rate=3e-4,
                                        conservative_weight=5.0, alpha_learning_rate=0.0, n_action_samples=10)
    elif args.algo == "iql":
        config = d3rlpy.algos.IQLConfig(batch_size=256, actor_learning_rate=3e-4, critic_learning_rate=3e-4,
                                        expectile=0.7, weight_temp=3.0, max_weight=100.0)
    else:
        config = d3rlpy.algos.BCQConfig(batch_size=256, actor_learning_rate=3e-4, critic_learning_rate=3e-4,
                                        imitator_learning_rate=3e-4, n_action_samples=10)
    algo = config.create(device="cpu:0")
    quiet = dict(show_progress=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=10**9)
    algo.fit(dataset, n_steps=200, n_steps_per_epoch=200, **quiet)  # warm-up: allocations, first-call overheads
    started = time.perf_counter()
    algo.fit(dataset, n_steps=args.steps, n_steps_per_epoch=args.steps, **quiet)
    seconds = time.perf_counter() - started
    print(json.dumps({"peer": "d3rlpy", "algo": args.algo, "version": d3rlpy.__version__, "torch": torch.__version__,
                      "updates_per_s": args.steps / seconds, "steps": args.steps}))


if __name__ == "__main__":
    main()
