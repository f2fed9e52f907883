"""Run a sweep: every job of a spec trained and evaluated, recorded in the results store, resumable.

`run_sweep(spec, store_path, workers=N)` adds the spec's jobs to the store, checks that the datasets its
unfinished jobs name can be built (each is built by the first worker that needs it), then starts N workers: with the local backend N processes, one per core,
each pinned to its core with a single-threaded XLA (on a compute-bound CPU that beats one process using every
core); with the Ray backend N one-CPU Ray tasks (a local Ray instance bound to 127.0.0.1, or the cluster at
`address`; the store and the run directories must then be on a filesystem every node sees). Either way the
workers run the same loop on the same store, so a spec gives the same store contents on both. A worker claims a
job, trains it into `runs/<job key>/` next to the store (a killed job resumes from its checkpoint), evaluates
it under every (attack, eps) of the spec (each stored as it completes, skipped when already stored), and
marks it done. Killing the sweep loses at most the work in flight; the same command again picks up there.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import threading
import time
import traceback
from pathlib import Path

from orad.errors import DatasetError, OradError
from orad.experiments.spec import ExperimentSpec, TrainJob
from orad.experiments.store import Store
from orad.rundir import RunDir

SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def runs_dir(store_path: Path) -> Path:
    return Path(store_path).parent / "runs"


def run_progress(store_path: Path, run: dict, evaluations: int) -> str:
    """Where a running job stands, read from its run directory (read-only, beside the worker writing it):
    'training: step 35000 of 100000 (44 updates/s)', 'robust critic's Q_R fit: chunk 6 of 10 done' (before its
    first chunk is saved: 'examining the policy, then chunk 1'), or 'evaluating: 5 evaluations stored'. A run
    directory on another host (a Ray cluster's) is not read here; without a run directory it says whether the
    job is being prepared here, runs elsewhere, or lost its worker."""
    from orad import checkpoint
    from orad.errors import RunDirError

    from orad.experiments.store import on_this_host, run_alive

    folder = runs_dir(store_path) / run["key"]
    if not run_alive(run):
        return "its worker is gone: the sweep hands the run out again"
    if not folder.is_dir():
        if on_this_host(run.get("worker")):
            return "preparing: no run directory yet (its dataset is being built or loaded)"
        return "its run directory is on its worker's machine"
    rundir = RunDir.at(folder)
    if not rundir.result_file.is_file():
        rows = [r for r in rundir.read_metrics() if "steps_per_s" in r]
        steps = json.loads(run["config"]).get("steps")
        if not rows:
            return f"training: starting (compiling, or resuming from its checkpoint) of {steps} steps"
        return f"training: step {rows[-1]['step']} of {steps} ({rows[-1]['steps_per_s']:.0f} updates/s)"
    fits = folder / "robust_critic"
    for partial in sorted(fits.glob("*.partial.msgpack")):
        try:
            meta = checkpoint.read_meta(partial)
            return f"robust critic's Q_R fit: chunk {meta['done']} of {meta['chunks']} done"
        except (RunDirError, KeyError, OSError):  # being written at this moment, or left damaged
            return "robust critic's Q_R fit: in progress"
    if fits.is_dir() and not any(fits.glob("*.json")):  # the folder is made when a fit starts, its record last
        return f"robust critic's Q_R fit: examining the policy, then chunk 1 ({evaluations} evaluations stored)"
    return f"evaluating: {evaluations} evaluations stored"


def train_config(job: TrainJob, spec: ExperimentSpec):
    """The TrainConfig of a sweep job: one seed, a checkpoint every 10 compiled calls, the spec's curve."""
    from orad.defenses import DefenseConfig
    from orad.training import TrainConfig

    settings = spec.evaluation
    # One compiled call per 1000 steps when that divides the run (else one call), a checkpoint every 10
    # calls; the learning curve's evaluations (multiples of 1000 steps) fall on call boundaries.
    log_every = 1_000 if job.steps % 1_000 == 0 else job.steps
    curve_every = 0 if not settings.curve_every else settings.curve_every if log_every == 1_000 else job.steps
    return TrainConfig(dataset=job.dataset, algo=job.algo, steps=job.steps, seeds=(job.seed,),
                       checkpoint_every=min(10 * log_every, job.steps), log_every=log_every,
                       eval_every=curve_every, eval_episodes=settings.curve_episodes,
                       defense=DefenseConfig(kind=job.defense, attack=job.training_attack, lam=job.lam,
                                             **job.conventions))


def train_group(jobs: list[TrainJob], spec: ExperimentSpec, store_path: Path, tracking=None) -> None:
    """Jobs that differ only in seed and lambda, trained as one vmapped program into their own run directories
    (`execute_job` then finds them trained and only evaluates them)."""
    from orad.training import train_vmapped

    runs = runs_dir(store_path)
    train_vmapped([train_config(j, spec) for j in jobs], [runs / j.key for j in jobs], runs / "vmapped",
                  progress=False, log=lambda _: None, tracking=tracking)


def execute_job(job: TrainJob, spec: ExperimentSpec, store: Store, store_path: Path, tracking=None) -> None:
    """Train `job` (or resume it) and store each evaluation of the spec; raises on failure. `tracking`
    (orad.tracking.TrackingConfig) also sends the run's metrics and each evaluation to its trackers."""
    from orad.attacks import AttackConfig, get_attack
    from orad.evaluation import evaluate
    from orad.policy import load_policy
    from orad.tracking import log_evaluations
    from orad.training import train

    out = runs_dir(store_path) / job.key
    settings = spec.evaluation
    # A run directory carried from another machine (benchmarks/paper_cpu.sh) holds a finished training on that
    # machine's build of the dataset: its evaluations go on with its policy, not refused for the data's bytes.
    result = train(train_config(job, spec), out, progress=False, log=lambda _: None, tracking=tracking,
                   finished_on_other_build=True)
    identity = RunDir.at(out).read_json(RunDir.at(out).run_file)["identity"] if tracking is not None else None
    policy = load_policy(out)
    # Scores stored by an earlier training of this run (another machine's, whose run directory is gone) are of
    # another policy: made again, never mixed with this one's.
    store.drop_evals_of_other_policies(job.key, policy.digest)
    fitted: dict = {}  # auxiliary models (Q_R), fitted on first need and cached in the run directory
    for attack, eps in spec.evaluations:
        protocol = settings.protocol(attack, job.algo)
        if store.has_eval(job.key, attack, eps, protocol):
            continue
        needs = get_attack(attack).auxiliary if attack != "clean" else None
        if needs is not None and needs.name not in fitted:
            aux_config = settings.auxiliary_config(needs)
            fitted[needs.name] = (needs.model_fn(aux_config), needs.fit(policy, out, aux_config)[0])
        started = time.perf_counter()
        evaluation = evaluate(policy, episodes=settings.episodes, attack=attack,
                              auxiliary=fitted.get(needs.name) if needs else None,
                              attack_config=AttackConfig(eps=eps, steps=settings.pgd_steps,
                                                         step_size=settings.step_size_at(eps)))
        store.record_eval(job.key, attack, eps, settings.episodes, float(evaluation.returns.mean()),
                          evaluation.normalized.ravel().tolist(), time.perf_counter() - started, protocol,
                          policy.digest)
        if tracking is not None and tracking.active:
            log_evaluations(tracking, out, [evaluation.summary()], result.steps, identity)
    run = RunDir.at(out)
    curve = [(row["step"], row["eval_return"], row["eval_normalized"]) for row in run.read_metrics()
             if "eval_normalized" in row]
    store.finish(job.key, result.wall_clock_s, result.updates_per_s, str(out), curve, _dataset_record(run, job),
                 result.machine)


def _dataset_record(run: RunDir, job: TrainJob) -> dict:
    """What the run trained on, for the store: its run.json's dataset fingerprint, and for a dataset orad
    builds, the zoo version it was built from."""
    record = dict(run.read_json(run.run_file)["identity"]["dataset"])
    return {**record, **_zoo_record(job.dataset)}


def _zoo_record(dataset: str) -> dict:
    """{zoo_version, zoo_digest} of the zoo entry a named dataset is built from today ({} for a file)."""
    from orad import zoo
    from orad.data import builder

    if dataset not in builder.NAMES:
        return {}
    env, _ = builder.parse_name(dataset)
    return {"zoo_version": zoo.env_version(env), "zoo_digest": zoo.env_digest(env)}


def check_auxiliaries(spec: ExperimentSpec) -> None:
    """Refuse, before anything trains, auxiliary settings (the spec's [eval.robust_critic]) that a dataset's
    environment cannot satisfy, e.g. an examination budget longer than its episodes allow: found only at
    evaluation time, it would fail every run after its training. Datasets given as paths are checked when run."""
    from orad.attacks import get_attack
    from orad.data import builder
    from orad.envs import ENVS
    from orad.errors import ConfigError

    needs = {get_attack(a).auxiliary for a in spec.evaluation.attacks if a != "clean"} - {None}
    for dataset in dict.fromkeys(j.dataset for j in spec.jobs):
        if dataset not in builder.NAMES:
            continue
        env = ENVS[builder.parse_name(dataset)[0]]
        for auxiliary in needs:
            try:
                spec.evaluation.auxiliary_config(auxiliary).validate(env.max_episode_steps)
            except ConfigError as err:
                raise ConfigError(f"spec {spec.name}, [eval.{auxiliary.name}] on {dataset}: {err}") from None


def check_same_zoo(store: Store, datasets: set[str]) -> None:
    """Refuse to add to a store whose runs on a named dataset were trained on another build of it (an earlier
    zoo entry): their numbers would be pooled with the new runs' under one name."""
    from orad.errors import ConfigError

    today_of: dict = {}  # each name's zoo record, read once
    for run in store.runs():
        dataset = json.loads(run["config"])["dataset"]
        record = json.loads(run["data"]) if run["data"] else {}
        if dataset not in datasets or "zoo_version" not in record:
            continue  # a file, or a run of orad <= 0.2, which did not record its data
        if dataset not in today_of:
            today_of[dataset] = _zoo_record(dataset)
        today = today_of[dataset]
        field = "zoo_digest" if "zoo_digest" in record else "zoo_version"
        if record[field] != today[field]:
            raise ConfigError(
                f"the store holds runs on {dataset} built from zoo v{record['zoo_version']}, but that name now "
                f"builds from zoo v{today['zoo_version']}'s {dataset.split('-')[0]} entry (other behaviour "
                "policies): new runs would be pooled with the old ones under one name. Use a new --store and "
                "keep this one for its reports")


def _worker(spec: ExperimentSpec, store_path: str, cpu: int | None, vmap: int = 1, tracking=None,
            first: frozenset[str] = frozenset()) -> None:
    """One worker process: pinned to `cpu`, single-threaded XLA, claims jobs until none is left."""
    _die_with_parent()
    if cpu is not None:
        os.environ["XLA_FLAGS"] = SINGLE_THREAD_XLA
        try:
            os.sched_setaffinity(0, {cpu})
        except (AttributeError, OSError):
            pass  # not Linux, or the CPU is not ours: run unpinned
    _worker_loop(spec, store_path, vmap, tracking, first)


def _worker_loop(spec: ExperimentSpec, store_path: str, vmap: int = 1, tracking=None,
                 first: frozenset[str] = frozenset()) -> None:
    """Claim jobs from the store and run them until none is left (the loop of every backend's workers). With
    `vmap` > 1 a worker claims up to that many jobs that differ only in seed and lambda, trains them as one
    vmapped program, then evaluates each. Jobs whose keys are in `first` are claimed before the others."""
    store = Store(store_path)
    while jobs := store.claim_group(width=vmap, first=first):
        beating = [_heartbeat(store_path, job.key) for job in jobs]
        try:
            if len(jobs) > 1:
                train_group(jobs, spec, Path(store_path), tracking)
            for job in jobs:
                _execute_recording_failure(job, spec, store, store_path, tracking)
        except Exception as err:  # the group's training failed: every member fails with its reason
            reason = str(err) if isinstance(err, OradError) else traceback.format_exc(limit=5)
            for job in jobs:
                store.fail(job.key, reason)
        finally:
            for stop in beating:
                stop.set()


def _execute_recording_failure(job: TrainJob, spec: ExperimentSpec, store: Store, store_path: str,
                               tracking=None) -> None:
    try:
        execute_job(job, spec, store, Path(store_path), tracking)
    except OradError as err:
        store.fail(job.key, str(err))
    except Exception:  # a bug or a crash in one job must not stop the sweep; the store keeps the trace
        store.fail(job.key, traceback.format_exc(limit=5))


def _heartbeat(store_path: str, key: str, every_s: float = 60.0) -> threading.Event:
    """Report to the store every minute, from a thread with its own connection, that this worker still runs
    `key` (what tells a live worker on another host from a dead one); set the returned event to stop."""
    stop = threading.Event()

    def beat():
        store = Store(store_path)
        while not stop.wait(every_s):
            store.beat(key)
        store.close()

    threading.Thread(target=beat, daemon=True, name=f"heartbeat-{key}").start()
    return stop


def _die_with_parent() -> None:
    """On Linux, have the kernel kill this worker when the sweep process dies (even by SIGKILL), so a killed
    sweep leaves no orphan working on its jobs; its jobs are handed out again when the sweep restarts."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _progress_line(counts: dict, started: float, done_at_start: int, total: int) -> str:
    done = counts["done"]
    rate = (done - done_at_start) / max(time.time() - started, 1e-9)
    left = total - done - counts["failed"]
    eta = f", ETA {left / rate / 60:.1f} min" if rate > 0 and left > 0 else ""
    return (f"sweep: {done}/{total} done, {counts['running']} running, {counts['failed']} failed, "
            f"{counts['pending']} pending, {(time.time() - started) / 60:.1f} min elapsed{eta}")


def _ray_worker(spec: ExperimentSpec, store_path: str, index: int, vmap: int = 1, tracking=None,
                first: frozenset[str] = frozenset()) -> None:
    """A Ray task: pinned like a local worker (to core `index` of its node), so that XLA partitions its work
    the same way and both backends compute the same numbers."""
    os.environ["XLA_FLAGS"] = SINGLE_THREAD_XLA
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[index % len(cpus)]})
    except (AttributeError, OSError):
        pass
    _worker_loop(spec, store_path, vmap, tracking, first)


def _start_ray(workers: int, address: str | None, log):
    try:
        import ray
    except ImportError:
        from orad.errors import ConfigError

        raise ConfigError("the Ray backend needs Ray: pip install 'orad[ray]'") from None
    env = {"env_vars": {"XLA_FLAGS": SINGLE_THREAD_XLA}}
    if address:
        ray.init(address=address, runtime_env=env, log_to_driver=False)
    else:  # a private local instance: loopback only, no dashboard
        ray.init(num_cpus=workers, include_dashboard=False, runtime_env=env, log_to_driver=False,
                 _node_ip_address="127.0.0.1")
    log(f"ray: {'cluster ' + address if address else 'local instance on 127.0.0.1'}, "
        f"{int(ray.cluster_resources().get('CPU', 0))} CPUs")
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_worker)
    return ray, remote


def first_keys(spec: ExperimentSpec, patterns: tuple[str, ...]) -> frozenset[str]:
    """The keys of the spec's jobs whose labels ('td3bc+actor(actor,1)/walker2d-expert/seed0') match one of the
    fnmatch `patterns`; a pattern that matches no job is refused (a typo would silently change nothing)."""
    from fnmatch import fnmatchcase

    from orad.errors import ConfigError

    matched = {p: {j.key for j in spec.jobs if fnmatchcase(j.label, p)} for p in patterns}
    for pattern, keys in matched.items():
        if not keys:
            raise ConfigError(f"--first {pattern!r} matches no run of spec {spec.name} (labels look like "
                              f"{spec.jobs[0].label!r}; * matches anything, so 'td3bc*/walker2d-*' matches every "
                              "TD3+BC run on walker2d)")
    return frozenset().union(*matched.values())


def _datasets_with_work(spec: ExperimentSpec, store: Store, first: frozenset[str] = frozenset()) -> list[str]:
    """The named datasets of the spec's jobs still pending or in flight, in the order the workers reach them."""
    from orad.data.registry import BUILDERS

    status = {run["key"]: run["status"] for run in store.runs()}
    jobs = sorted(spec.jobs, key=lambda j: j.key not in first)
    return [d for d in dict.fromkeys(j.dataset for j in jobs if status.get(j.key) in ("pending", "running"))
            if d in BUILDERS]  # a path is read by each worker as it is


def _check_buildable(names: list[str]) -> None:
    """Refuse, before any worker starts, a named dataset the zoo cannot build. The building itself is left to
    the first worker that needs each one (under a lock, so a second worker waits for that build): a resumed
    sweep on a new machine then makes only the data of the runs it reaches, while the other core trains."""
    from orad.data.registry import build_reason, expected_size

    for name in names:
        if build_reason(name) and expected_size(name) is None:
            raise DatasetError(f"dataset {name}: the zoo has no behaviour policies to build it from yet")


def run_sweep(spec: ExperimentSpec, store_path: str | os.PathLike, workers: int | None = None,
              log=print, poll_s: float = 2.0, backend: str = "local", address: str | None = None,
              vmap: int = 1, tracking=None, first: tuple[str, ...] = ()) -> dict[str, int]:
    """Run (or resume) `spec` into the store at `store_path` with `workers` local processes or Ray tasks; with
    `vmap` > 1 each worker trains up to that many runs that differ only in seed and lambda as one program.
    `tracking` (orad.tracking.TrackingConfig; its group is the spec's name) logs every run to its trackers.
    `first`: label patterns (fnmatch, e.g. 'td3bc*/walker2d-*'); the runs they match are taken before the others
    (the order changes no number: each run's result depends on its own seed only)."""
    from orad.errors import ConfigError

    if backend not in ("local", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; valid: local, ray")
    if not isinstance(vmap, int) or isinstance(vmap, bool) or vmap < 1:
        raise ConfigError(f"--vmap must be a positive integer (got {vmap!r})")
    check_auxiliaries(spec)
    ahead = first_keys(spec, first)
    store_path = Path(store_path)
    store = Store(store_path)
    check_same_zoo(store, {job.dataset for job in spec.jobs})
    added = store.add_jobs(spec.name, list(spec.jobs))
    total = len(spec.jobs)
    # finished runs the spec asks more of (another radius, other PGD settings): open again for those evaluations
    algo_of = {j.key: j.algo for j in spec.jobs}
    reopened = store.reopen_incomplete(
        list(algo_of), lambda key: [(a, e, spec.evaluation.protocol(a, algo_of[key])) for a, e in spec.evaluations])
    log(f"sweep {spec.name}: {total} runs x {len(spec.evaluations)} evaluations, store {store_path} "
        f"({added} new, {total - added} already there" + (f", {reopened} to evaluate again" if reopened else "") + ")")
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    workers = workers or len(cpus)
    if first:
        log(f"sweep: {len(ahead)} runs matching {', '.join(first)} go first")
    _check_buildable(_datasets_with_work(spec, store, ahead))
    started, done_at_start = time.time(), store.counts()["done"]
    if backend == "ray":
        ray, remote = _start_ray(workers, address, log)
        try:
            pending = [remote.remote(spec, str(store_path), i, vmap, tracking, ahead) for i in range(workers)]

            def running() -> bool:
                nonlocal pending
                _, pending = ray.wait(pending, timeout=poll_s)
                return bool(pending)

            return _watch(running, store, started, done_at_start, total, log, 0.0)
        finally:
            ray.shutdown()
    context = multiprocessing.get_context("spawn")  # fresh interpreters: XLA flags apply before JAX loads
    processes = [context.Process(target=_worker, args=(spec, str(store_path), cpus[i % len(cpus)], vmap, tracking,
                                                       ahead), daemon=True) for i in range(workers)]
    for process in processes:
        process.start()
    try:
        return _watch(lambda: any(p.is_alive() for p in processes), store, started, done_at_start, total, log, poll_s)
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
            process.join()


def _watch(running, store: Store, started: float, done_at_start: int, total: int, log, poll_s: float) -> dict:
    """Log a progress line whenever the counts change (and at least once a minute) while `running()` is true;
    the final counts."""
    last, logged = None, 0.0
    while running():
        counts = store.counts()
        if counts != last or time.time() - logged > 60:
            log(_progress_line(counts, started, done_at_start, total))
            last, logged = counts, time.time()
        time.sleep(poll_s)
    counts = store.counts()
    log(_progress_line(counts, started, done_at_start, total))
    return counts
