"""The arithmetic limit every speed row is set against: the best float32 GEMM rate this machine reaches in the
thread layout of that row, measured in the same run as the row.

    .venv/bin/python benchmarks/machine_limit.py                  # one process, all its threads
    .venv/bin/python benchmarks/machine_limit.py --processes 2    # 2 processes pinned one per core, 1 thread each

Why large products: a lone 256x256x256 product runs far below what the cores deliver (on a 2-core Xeon 137
GFLOP/s against 224 for 2048^3 in the same minute), so a "floor" taken from it is exceeded by real programs.
The limit is the best rate over square products of several sizes and over every GEMM library at hand: XLA's
(what orad runs), numpy's BLAS, and PyTorch's when the d3rlpy peer environment exists (what d3rlpy runs).

Layouts (the two the benchmarks use):
- `processes=1`: this process with the threads its libraries take by default (all cores); it bounds a row
  measured in one process.
- `processes=P`: P processes, each pinned to its own core with single-threaded XLA/BLAS, measuring at the same
  moment; the limit is the sum of their rates. It bounds a row measured as P pinned processes.

A row's fraction is (its updates/s) x (its FLOPs per update, as XLA counts them) / limit. Element-wise work is
counted at the GEMM rate, which it never reaches, so a program cannot honestly exceed 100%; a row that does
(the machine sped up between probe and row, which a shared VM does) is flagged by `share`, not hidden.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIZES = (256, 512, 1024, 2048)
# Enough products per timing that dispatch is noise (about 2 GFLOP: 10-20 ms here), best of REPEATS timings.
WORK_PER_TIMING = 2e9
REPEATS = 5
SINGLE_THREAD_ENV = {
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
}
PEER_PYTHON = ROOT / ".venv-d3rlpy" / "bin" / "python"


def gemm_flops(m: int, k: int, n: int) -> int:
    """FLOPs of one (m, k) x (k, n) product: a multiply and an add per term."""
    return 2 * m * k * n


def xla_flops(fn, *args) -> float:
    """FLOPs of `fn(*args)` as XLA counts them on the compiled program (a loop body is counted once)."""
    import jax

    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list) else analysis
    return float(analysis["flops"])


def _best_seconds(run, repeats: int = REPEATS) -> float:
    run()  # compile / first-touch
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - started)
    return best


def _reps(n: int) -> int:
    return max(1, round(WORK_PER_TIMING / gemm_flops(n, n, n)))


def _xla_rate(n: int) -> float:
    import jax
    import jax.numpy as jnp

    reps = _reps(n)
    a, b = jnp.full((n, n), 0.01, jnp.float32), jnp.full((n, n), 0.01, jnp.float32)
    # Each product feeds the next, so XLA cannot drop or merge any; the scale keeps values finite.
    loop = jax.jit(lambda a, b: jax.lax.fori_loop(0, reps, lambda i, x: (x @ b) * 0.5, a))
    seconds = _best_seconds(lambda: loop(a, b).block_until_ready())
    return gemm_flops(n, n, n) * reps / seconds / 1e9


def _numpy_rate(n: int) -> float:
    import numpy as np

    reps = _reps(n)
    a, b = np.full((n, n), 0.01, np.float32), np.full((n, n), 0.01, np.float32)
    out = np.empty_like(a)

    def run():
        for _ in range(reps):
            np.matmul(a, b, out=out)

    return gemm_flops(n, n, n) * reps / _best_seconds(run) / 1e9


def _torch_rate(n: int) -> float:
    import torch

    reps = _reps(n)
    a, b = torch.full((n, n), 0.01), torch.full((n, n), 0.01)
    out = torch.empty_like(a)

    def run():
        for _ in range(reps):
            torch.matmul(a, b, out=out)

    return gemm_flops(n, n, n) * reps / _best_seconds(run) / 1e9


BACKENDS = {"xla": ("jax", _xla_rate), "numpy": ("numpy", _numpy_rate), "torch": ("torch", _torch_rate)}


def probe(sizes=SIZES, backends=("xla", "numpy", "torch")) -> list[dict]:
    """GFLOP/s of square float32 products in this process, one entry per (backend, size); backends whose
    library is not installed here are skipped."""
    import importlib.util

    if "torch" in backends and importlib.util.find_spec("torch") is not None:
        import torch

        if "OMP_NUM_THREADS" not in os.environ:  # torch's default may leave cores idle
            torch.set_num_threads(len(os.sched_getaffinity(0)))
    found = []
    for backend in backends:
        module, rate = BACKENDS[backend]
        if importlib.util.find_spec(module) is None:
            continue
        found += [{"backend": backend, "n": n, "gflops": rate(n)} for n in sizes]
    return found


@dataclass
class Limit:
    """The best GEMM rate of one thread layout, over every probe taken of it in this run."""

    processes: int
    gflops: float
    best: str  # which product reached it, e.g. "xla 2048^3"
    readings: list[float] = field(default_factory=list)  # the limit each probe of this run found
    backends: tuple[str, ...] = ()
    per_process: list[dict] = field(default_factory=list)  # each process's best rate and the cores it ran on
    by_library: dict[str, float] = field(default_factory=dict)  # the same limit reached with one library only

    @property
    def layout(self) -> str:
        if self.processes == 1:
            return "1 process, all threads"
        return f"{self.processes} processes pinned 1 core each (sum)"

    def merged(self, other: "Limit") -> "Limit":
        """The higher of two probes of the same layout (taken before and after the rows): a row is set against
        the fastest the machine was seen to be in its run."""
        assert other.processes == self.processes
        top = self if self.gflops >= other.gflops else other
        by_library = {lib: max(self.by_library.get(lib, 0.0), other.by_library.get(lib, 0.0))
                      for lib in sorted(set(self.by_library) | set(other.by_library))}
        return Limit(self.processes, top.gflops, top.best, self.readings + other.readings,
                     tuple(sorted(set(self.backends) | set(other.backends))), top.per_process, by_library)

    def updates_per_s(self, flops_per_update: float) -> float:
        """The most updates/s a program of this many FLOPs per update could reach at this limit."""
        return self.gflops * 1e9 / flops_per_update

    def share(self, rate: float, flops_per_update: float) -> str:
        """A row's fraction of the limit as a table cell; above 100% it carries the flag '(!)' (see NOTE)."""
        fraction = rate * flops_per_update / (self.gflops * 1e9)
        return f"{fraction:.0%}" + (" (!)" if fraction > 1 else "")

    def describe(self) -> str:
        readings = ", ".join(f"{r:.0f}" for r in self.readings)
        libraries = ", ".join(f"{lib} {rate:.0f}" for lib, rate in self.by_library.items()) or ", ".join(self.backends)
        return (f"{self.layout}: **{self.gflops:.0f} GFLOP/s** ({self.best}; probes in this run: {readings}; "
                f"best per library: {libraries})")


NOTE = ("A fraction marked (!) is above the limit measured in the same run: that row ran faster than any float32 "
        "product did when the limit was probed (before and after the rows; the higher is used), so the shared "
        "machine's speed changed during the run. Read such a row as 'at the limit', not above it.")


def _from_probes(processes: int, reports: list[dict]) -> Limit:
    """The limit of a layout from each of its processes' reports ({"cpus": [...], "probes": [...]})."""
    tops = [max(report["probes"], key=lambda p: p["gflops"]) for report in reports]
    total = sum(t["gflops"] for t in tops)
    best = ", ".join(sorted({f"{t['backend']} {t['n']}^3" for t in tops}))
    backends = tuple(sorted({p["backend"] for report in reports for p in report["probes"]}))
    per_process = [{"cpus": report["cpus"], **top} for report, top in zip(reports, tops)]
    by_library = {lib: sum(max((p["gflops"] for p in report["probes"] if p["backend"] == lib), default=0.0)
                           for report in reports) for lib in backends}
    return Limit(processes, total, best, [total], backends, per_process, by_library)


def _report(sizes, backends) -> dict:
    return {"cpus": sorted(os.sched_getaffinity(0)), "probes": probe(sizes, backends)}


def _child(python: str, sizes, backends, cpu: int | None):
    """A probe process; pinned to `cpu` with single-threaded libraries unless cpu is None. It says "ready" once
    its libraries are imported and probes when told "go" on its stdin, so pinned probes run at the same time."""
    cmd = [python, __file__, "--child", "--sizes", ",".join(map(str, sizes)), "--backends", ",".join(backends)]
    env = dict(os.environ)
    if cpu is not None:
        cmd = ["taskset", "-c", str(cpu), *cmd]
        env.update(SINGLE_THREAD_ENV)
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)


def _run_together(procs) -> list[list[dict]]:
    for proc in procs:
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError("a GEMM probe process failed to start")
    for proc in procs:
        proc.stdin.write("go\n")
        proc.stdin.flush()
    results = []
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"a GEMM probe process failed with status {proc.returncode}")
        results.append(json.loads(out.strip().splitlines()[-1]))
    return results


def measure(processes: int = 1, sizes=SIZES, peer: bool = True) -> Limit:
    """Probe the limit of a layout now. processes=1 probes in this process (XLA's client here is the one the
    rows use) and, with `peer`, torch in the d3rlpy environment; processes=P starts P pinned single-thread
    probes that start together, so they run at the same moment."""
    if processes == 1:
        report = _report(sizes, ("xla", "numpy"))
        if peer and PEER_PYTHON.exists():
            report["probes"] += _run_together([_child(str(PEER_PYTHON), sizes, ("torch",), None)])[0]["probes"]
        return _from_probes(1, [report])
    cpus = sorted(os.sched_getaffinity(0))
    if processes > len(cpus):
        raise ValueError(f"{processes} pinned processes need {processes} cores; this process may use {len(cpus)}")
    procs = [_child(sys.executable, sizes, ("xla", "numpy"), cpu) for cpu in cpus[:processes]]
    return _from_probes(processes, _run_together(procs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--processes", type=int, default=1, help="pinned processes (1: this process, all threads)")
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)), help="square product sizes to probe")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--backends", default="xla,numpy", help=argparse.SUPPRESS)
    args = parser.parse_args()
    try:
        sizes = tuple(int(n) for n in args.sizes.split(","))
    except ValueError:
        parser.error(f"--sizes must be comma-separated integers (got {args.sizes!r})")
    if args.child:
        import importlib
        import importlib.util

        backends = tuple(args.backends.split(","))
        for backend in backends:  # import before "ready", so the probes themselves overlap
            if importlib.util.find_spec(BACKENDS[backend][0]):
                importlib.import_module(BACKENDS[backend][0])
        print("ready", flush=True)
        sys.stdin.readline()
        print(json.dumps(_report(sizes, backends)))
        return
    if args.processes < 1 or any(n < 1 for n in sizes):
        parser.error("--processes and --sizes must be positive")
    try:
        limit = measure(args.processes, sizes)
    except ValueError as err:
        parser.error(str(err))
    print(limit.describe())


if __name__ == "__main__":
    main()
