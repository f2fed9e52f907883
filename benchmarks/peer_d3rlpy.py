"""d3rlpy's TD3+BC updates/s on the same data and batch size (run inside .venv-d3rlpy, see benchmarks/README.md).

Prints one JSON line: {"peer": "d3rlpy", "version": ..., "updates_per_s": ...}. The timed part is
`fit(n_steps=N)` after a warm-up fit, with logging and saving turned off: what a user of d3rlpy gets.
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
    args = parser.parse_args()

    import d3rlpy
    import torch

    torch.set_num_threads(args.threads)
    data = np.load(args.data)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=data["observations"], actions=data["actions"], rewards=data["rewards"],
        terminals=data["terminals"].astype(np.float32), timeouts=data["timeouts"].astype(np.float32),
    )
    algo = d3rlpy.algos.TD3PlusBCConfig(batch_size=256, actor_learning_rate=3e-4, critic_learning_rate=3e-4,
                                        alpha=2.5, update_actor_interval=2).create(device="cpu:0")
    quiet = dict(show_progress=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=10**9)
    algo.fit(dataset, n_steps=200, n_steps_per_epoch=200, **quiet)  # warm-up: allocations, first-call overheads
    started = time.perf_counter()
    algo.fit(dataset, n_steps=args.steps, n_steps_per_epoch=args.steps, **quiet)
    seconds = time.perf_counter() - started
    print(json.dumps({"peer": "d3rlpy", "version": d3rlpy.__version__, "torch": torch.__version__,
                      "updates_per_s": args.steps / seconds, "steps": args.steps}))


if __name__ == "__main__":
    main()
