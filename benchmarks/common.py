"""What every benchmark shares: the machine's name, the d3rlpy peer run, XLA's FLOP count of an update, and
rewriting one marked section of docs/BENCHMARKS.md (leaving the other benchmarks' sections as they are). The
arithmetic limit the rows are set against is machine_limit.py."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

HEADER = """# Benchmarks

Every row is produced by a script in `benchmarks/`; each section names its command, machine and date.
Rerun a script to refresh its section (the others are left untouched).
"""


def write_section(path: Path, key: str, title: str, body: str) -> None:
    text = path.read_text() if path.exists() else HEADER
    begin, end = f"<!-- begin {key} -->", f"<!-- end {key} -->"
    section = f"{begin}\n## {title}\n\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: section, text) if pattern.search(text) else text.rstrip() + "\n\n" + section + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def cpu_name() -> str:
    """The CPU in words, with its family and model numbers (orad.machine.cpu): "Intel Xeon" alone names CPUs of
    very different speeds."""
    from orad import machine

    return machine.cpu()


def measure_d3rlpy(algo: str, steps: int, threads: int = 2) -> dict | None:
    """d3rlpy's updates/s for `algo` on the same data and batch size (peer_d3rlpy.py inside .venv-d3rlpy, made
    by `make peer-venv`); None when that environment is missing."""
    python = ROOT / ".venv-d3rlpy" / "bin" / "python"
    if not python.exists():
        return None
    from orad.data import load_dataset
    from orad.data.npz import write

    dataset, _ = load_dataset("hopper-standin")
    path = write(ROOT / "runs" / "bench" / "hopper-standin.npz", dataset)
    out = subprocess.run([str(python), str(ROOT / "benchmarks" / "peer_d3rlpy.py"), "--data", str(path),
                          "--steps", str(steps), "--algo", algo, "--threads", str(threads)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def flops_per_step(chunk, state, data, algo, algo_config, *extra) -> float:
    """FLOPs of one critic gradient step, counted by XLA on the compiled update (a scan body is counted once,
    so a 1-update chunk gives one update's cost), divided by the critic steps an update performs. For a
    vmapped chunk this is the cost of all its members together; `extra` are the chunk's further arguments."""
    analysis = chunk.lower(state, data, 1, *extra).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list) else analysis
    return float(analysis["flops"]) / algo.steps_per_update(algo_config)
