"""Online SAC throughput and dataset build time, written into docs/BENCHMARKS.md.

    .venv/bin/python benchmarks/data_speed.py [--build-transitions 1000000]

- online SAC: environment steps per second (one gradient update per step after warm-up) on Hopper-v5, the
  median of the per-loop rates after the first (compiling) loops. Target: 250 steps/s per process.
- build: `builder.build` end to end (rollouts of 32 parallel environments with stochastic actions + writing the
  D4RL-format HDF5) for 1M transitions per environment. Target: at most 5 minutes per 1M. The benchmark uses a
  throw-away zoo of randomly initialised actors (rollout cost does not depend on the weights; the episode
  lengths do, so the random level's short episodes, with their many resets, are the slow case).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_name, write_section  # noqa: E402


def sac_steps_per_s(workdir: Path, steps: int = 8000) -> float:
    from orad.data.online_sac import OnlineSACConfig, train_online_sac

    config = OnlineSACConfig(env="hopper", total_steps=steps, snapshot_every=steps, checkpoint_every=steps,
                             snapshot_episodes=1)
    train_online_sac(config, workdir / "sac", log=lambda _: None)
    rows = [json.loads(line) for line in (workdir / "sac" / "metrics.jsonl").read_text().splitlines()]
    return statistics.median(r["steps_per_s"] for r in rows[3:-1])  # skip warm-up/compile and the snapshot loop


def throwaway_zoo(folder: Path) -> None:
    """A zoo whose random, medium and expert policies are all the initial SAC actor of seed 0."""
    import jax

    from orad import checkpoint, fileio, zoo
    from orad.algos import sac
    from orad.data.online_sac import snapshot_params
    from orad.envs import ENVS

    manifest = {"version": 1, "envs": {}}
    config = sac.SACConfig()
    for name, spec in ENVS.items():
        params = snapshot_params(sac.init(config, jax.random.key(0), spec.obs_dim, spec.act_dim).actor)
        rel = f"{name}/random.msgpack"
        (folder / name).mkdir(parents=True, exist_ok=True)
        checkpoint.save(folder / rel, params, {"step": 0})
        entry = {"file": rel, "sha256": zoo.sha256_of(folder / rel), "step": 0}
        manifest["envs"][name] = {
            "sac_config": {"lr": 3e-4, "batch_size": 256, "discount": 0.99, "tau": 0.005, "hidden": [256, 256],
                           "target_entropy_scale": 1.0},
            "policies": {"random": entry, "medium": entry, "expert": entry},
            "replay_path": {"warmup_steps": 1000, "size": 1000, "segments": []},
            "reference_returns": {"random": 0.0, "expert": 1.0},
        }
    fileio.write_json(folder / "manifest.json", manifest)


def build_seconds(workdir: Path, env: str, transitions: int) -> float:
    from orad.data import builder

    started = time.perf_counter()
    builder.build(f"{env}-random", workdir / f"{env}.hdf5", transitions=transitions, seed=0)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--build-transitions", type=int, default=1_000_000)
    parser.add_argument("--only", choices=("sac", "build"), default=None, help="measure (and rewrite) one section")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        os.environ["ORAD_ZOO"] = str(workdir / "zoo")
        throwaway_zoo(workdir / "zoo")
        sac_rate = sac_steps_per_s(workdir) if args.only in (None, "sac") else None
        builds = ({env: build_seconds(workdir, env, args.build_transitions) for env in ("hopper", "halfcheetah", "walker2d")}
                  if args.only in (None, "build") else None)
    n = args.build_transitions
    print(json.dumps({"sac_steps_per_s": sac_rate, "build_seconds": builds, "transitions": n}, indent=2))
    if args.no_write:
        return
    header = [f"Machine: {cpu_name()}, {os.cpu_count()} cores; {date.today().isoformat()}", ""]
    table = ["| measurement | result | target |", "|---|---:|---:|"]
    if sac_rate is not None:
        lines = header + ["Command: `.venv/bin/python benchmarks/data_speed.py --only sac`", ""] + table + [
            f"| online SAC, Hopper-v5, env steps/s (1 update per step, 1 process, 2 threads) | {sac_rate:.0f} | >= 250 |",
            "", f"So 1M steps (one zoo run, `orad zoo train ENV`) take about {1e6 / sac_rate / 3600:.1f} h here."]
        write_section(ROOT / "docs" / "BENCHMARKS.md", "sac-speed", "Online SAC", "\n".join(lines))
    if builds is not None:
        lines = header + [f"Command: `.venv/bin/python benchmarks/data_speed.py --only build --build-transitions {n}`",
                          ""] + table
        for env, seconds in builds.items():
            per_million = seconds * 1_000_000 / n
            lines.append(f"| `orad data build {env}-random`, {n:,} transitions | {seconds:.0f} s "
                         f"({per_million / 60:.1f} min per 1M) | <= 5 min per 1M |")
        write_section(ROOT / "docs" / "BENCHMARKS.md", "build-speed", "Dataset building", "\n".join(lines))


if __name__ == "__main__":
    main()
