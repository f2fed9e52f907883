"""Write docs/DATASETS.md: every D4RL-protocol dataset orad builds, beside D4RL's own.

    .venv/bin/python docs/datasets_table.py                 # builds what is not cached yet (full size), then writes
    .venv/bin/python docs/datasets_table.py --d4rl ~/d4rl   # also reads real D4RL v2 files for D4RL's columns

orad's columns come from the built files (the cache of `orad data build`) and from the zoo manifest; D4RL's
from D4RL's v2 files when `--d4rl DIR` holds them (DIR/hopper-medium-v2.hdf5, ...), else only the levels and
sizes D4RL documents (marked ~). Nothing here is typed by hand. Returns are per episode in the file (a
medium-replay file's episodes include its first, random ones; the last episode of a file may be cut short).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from orad import zoo  # noqa: E402
from orad.data import builder, d4rl  # noqa: E402
from orad.data.registry import ensure_built  # noqa: E402
from orad.envs import get_env  # noqa: E402
from orad.scores import normalized_score  # noqa: E402
from orad.zoo.export import D4RL_MEDIUM_LEVELS, D4RL_REPLAY_SIZES, MEDIUM_BAND  # noqa: E402

# What D4RL documents without its files (REFERENCE.md): the normalised level of its expert and medium data and the
# size of its medium-replay buffers. medium-expert is medium + expert (2M), random/medium/expert 1M.
D4RL_EXPERT_LEVELS = {"hopper": 108.0, "halfcheetah": 88.0, "walker2d": 107.0}
EXPERT_TARGETS = {"hopper": 100.0, "halfcheetah": 83.0, "walker2d": 100.0}  # issue 16's bar for the zoo's experts
REPLAY_TOLERANCE = 0.25


def documented(env: str, level: str) -> dict:
    sizes = {"medium-replay": D4RL_REPLAY_SIZES[env], "medium-expert": 2_000_000}
    levels = {"expert": D4RL_EXPERT_LEVELS[env], "medium": D4RL_MEDIUM_LEVELS[env]}
    return {"transitions": sizes.get(level, 1_000_000), "normalized_mean": levels.get(level), "approximate": True}


def measured(path: Path, env: str) -> dict:
    data = d4rl.read(path, env)
    returns = data.episode_returns
    normalized = normalized_score(get_env(env), returns)
    ends = data.episode_ends
    return {"transitions": data.size, "episodes": len(returns), "return_mean": float(returns.mean()),
            "return_std": float(returns.std()), "normalized_mean": float(normalized.mean()),
            "normalized_std": float(normalized.std()), "terminal_fraction": float(data.terminals[ends].mean()),
            "zoo_version": d4rl.read_metadata(path).get("zoo_version"), "approximate": False}


def behaviour(env: str, level: str) -> dict:
    """The zoo policy behind a dataset: training step(s) and its 100-episode score from the manifest."""
    entry = zoo.env_manifest(env)
    policies = entry["policies"]
    spec = get_env(env)

    def score(name):
        p = policies[name]
        return f"{p['return_mean']:.0f} ({float(normalized_score(spec, p['return_mean'])):.1f})"

    if level == "medium-replay":
        return {"step": f"0-{entry['replay_path']['size']:,}", "policy": "training path"}
    if level == "medium-expert":
        return {"step": f"{policies['medium']['step']:,} + {policies['expert']['step']:,}",
                "policy": f"{score('medium')} + {score('expert')}"}
    return {"step": f"{policies[level]['step']:,}", "policy": score(level)}


def verdict(env: str, level: str, ours: dict) -> str:
    """Whether the dataset sits where issue 16 asks (D4RL's level), with the number either way."""
    if level == "expert":
        got, bar = float(normalized_score(get_env(env), zoo.env_manifest(env)["policies"]["expert"]["return_mean"])), \
            EXPERT_TARGETS[env]
        return f"{'yes' if got >= bar else 'NO'} (policy {got:.1f}, target >= {bar:g})"
    if level == "medium":
        got = float(normalized_score(get_env(env), zoo.env_manifest(env)["policies"]["medium"]["return_mean"]))
        target = D4RL_MEDIUM_LEVELS[env]
        ok = abs(got - target) <= MEDIUM_BAND
        return f"{'yes' if ok else 'NO'} (policy {got:.1f}, target {target:g} +- {MEDIUM_BAND:g})"
    if level == "medium-replay":
        size, target = ours["transitions"], D4RL_REPLAY_SIZES[env]
        ok = abs(size - target) <= REPLAY_TOLERANCE * target
        return f"{'yes' if ok else 'NO'} ({size / target - 1:+.0%} of D4RL's {target:,})"
    return ""


def cell(row: dict | None, key: str, fmt: str) -> str:
    if not row or row.get(key) is None:
        return "-"
    return ("~" if row.get("approximate") else "") + format(row[key], fmt)


def spread(row: dict | None, mean: str, std: str, fmt: str) -> str:
    if not row or row.get(std) is None:
        return cell(row, mean, fmt)
    return f"{format(row[mean], fmt)} +- {format(row[std], fmt)}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(ROOT / "docs" / "DATASETS.md"))
    parser.add_argument("--d4rl", help="folder with D4RL's v2 files (hopper-medium-v2.hdf5, ...)")
    parser.add_argument("--names", nargs="*", default=builder.NAMES, help="dataset names (default: all 15)")
    parser.add_argument("--json", help="also write every number to this JSON file")
    args = parser.parse_args()

    rows = []
    for name in args.names:
        env, level = builder.parse_name(name)
        path = ensure_built(name, log=lambda line: print(line, file=sys.stderr))
        ours = measured(path, env)
        theirs = documented(env, level)
        if args.d4rl and (Path(args.d4rl) / f"{name}-v2.hdf5").is_file():
            theirs = measured(Path(args.d4rl) / f"{name}-v2.hdf5", env)
        rows.append({"name": name, "env": env, "level": level, "orad": ours, "d4rl": theirs,
                     "behaviour": behaviour(env, level), "at_d4rl_level": verdict(env, level, ours)})

    versions = sorted({f"{r['env']} v{zoo.env_version(r['env'])}" for r in rows})
    lines = [
        "# Datasets: orad's D4RL-protocol builds beside D4RL's",
        "",
        f"Generated by `.venv/bin/python docs/datasets_table.py` on {datetime.date.today()} (zoo: "
        f"{', '.join(versions)}; do not edit by hand). orad builds each name from the committed behaviour-policy "
        "zoo on gymnasium v5 (`orad data build NAME`); D4RL's files were made on gym v2 / mujoco-py.",
        "",
        "Returns are per episode of the file; normalised with D4RL's reference scores (the paper's). `~` marks "
        "what D4RL documents (REFERENCE.md: levels and sizes) where its files were not read (`--d4rl DIR`); "
        "`-` what is not known without them. *terminal* is the fraction of episodes that end by termination "
        "(a fall) rather than by the 1000-step timeout. *policy* is the behaviour policy's own score on 100 "
        "stochastic episodes (raw, normalised), from `src/orad/zoo/manifest.json`; *step* its SAC training step.",
        "",
        "| dataset | transitions (orad / D4RL) | episodes (orad / D4RL) | return, raw (orad) | normalised (orad) "
        "| normalised (D4RL) | terminal (orad / D4RL) | policy step | policy return | at D4RL's level |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    missing = [n for n in builder.NAMES if n not in args.names]
    if missing:  # a partial table says what it leaves out
        lines[3:3] = ["", f"Not in this table: {', '.join(missing)} (`--names` left them out)."]
    for r in rows:
        o, d, b = r["orad"], r["d4rl"], r["behaviour"]
        lines.append(
            f"| {r['name']} | {o['transitions']:,} / {cell(d, 'transitions', ',')} | {o['episodes']:,} / "
            f"{cell(d, 'episodes', ',')} | {spread(o, 'return_mean', 'return_std', '.0f')} | "
            f"{spread(o, 'normalized_mean', 'normalized_std', '.1f')} | "
            f"{spread(d, 'normalized_mean', 'normalized_std', '.1f')} | {o['terminal_fraction']:.2f} / "
            f"{cell(d, 'terminal_fraction', '.2f')} | {b['step']} | {b['policy']} | {r['at_d4rl_level']} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.out} ({len(rows)} datasets)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
