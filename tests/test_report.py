"""`orad report` on a real SQLite store filled with known scores: the numbers of every table are checked against
their definitions (IQM = 25% trimmed mean, % change, lambda selection, probability of improvement, cost)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as scipy_stats

from conftest import run_cli
from orad.experiments.spec import TrainJob
from orad.experiments.store import Store

DATASETS = ["hopper-expert", "walker2d-expert", "walker2d-medium-replay"]
SEEDS = [0, 1, 2]
EVALS = [("clean", 0.0), ("random", 0.05), ("random", 0.1), ("critic", 0.05), ("critic", 0.1)]


def _score(job: TrainJob, attack: str, eps: float) -> float:
    """A known score: the defense keeps more of the clean score under attack; lambda 1 beats lambda 0.1 except on
    seed 0 (where the held-out selection must then pick 0.1)."""
    base = 60.0 + 10 * DATASETS.index(job.dataset) + job.seed
    drop = {"clean": 0.0, "random": 100.0, "critic": 300.0}[attack] * eps
    if job.defense != "none":
        better = (job.lam == 1.0) != (job.seed == 0)
        drop *= 0.3 if better else 0.6
    return base - drop


def _fill(path) -> dict[str, TrainJob]:
    jobs = [TrainJob("td3bc", d, "none", "", 0.0, s, 1000) for d in DATASETS for s in SEEDS]
    jobs += [TrainJob("td3bc", d, "actor", "actor", lam, s, 1000) for d in DATASETS for lam in (0.1, 1.0)
             for s in SEEDS]
    jobs += [TrainJob("cql", "walker2d-expert", "none", "", 0.0, s, 1000) for s in SEEDS]
    store = Store(path)
    store.add_jobs("synthetic", jobs)
    by_key = {j.key: j for j in jobs}
    while (job := store.claim()) is not None:
        rate = {"td3bc": 300.0, "cql": 20.0}[job.algo] / (1.3 if job.defense != "none" else 1.0)
        for attack, eps in EVALS:
            score = _score(job, attack, eps)
            store.record_eval(job.key, attack, eps, 2, score * 30, [score - 1, score + 1], 0.5)
        curve = [(500, 10.0, 20.0 + job.seed), (1000, 20.0, _score(job, "clean", 0.0))]
        machine = None if job.seed == 2 else "CPU A (family 6, model 85), 1 of 2 cores"  # seed 2: not recorded
        store.finish(job.key, 1000 / rate, rate, "nowhere", curve, machine=machine)
    store.close()
    return by_key


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    jobs = _fill(root / "results.sqlite")
    done = run_cli("report", str(root / "results.sqlite"), "--out", str(root / "paper"), "--reps", "300")
    assert done.returncode == 0, done.stderr
    held_out = run_cli("report", str(root / "results.sqlite"), "--out", str(root / "held-out"), "--reps", "300",
                       "--select", "first-seed")
    assert held_out.returncode == 0, held_out.stderr
    fixed = run_cli("report", str(root / "results.sqlite"), "--out", str(root / "fixed"), "--reps", "300",
                    "--lambda", "0.1")  # the lambda the paper's selection does not choose
    assert fixed.returncode == 0, fixed.stderr
    return root, jobs, done.stdout


def _summary(root, name="paper") -> dict:
    return json.loads((root / name / "summary.json").read_text())


def test_every_table_and_figure_is_written_and_the_report_names_them(report):
    root, _, stdout = report
    for name in ("table1.md", "table1.tex", "aggregate.md", "per_task.md", "improvement.md", "algorithms.md", "lambda.md",
                 "training_cost.md", "paper_comparison.md", "claims.md", "aggregate.png", "robustness.png", "profiles.png", "training_cost.png", "learning_curves.png"):
        assert (root / "paper" / name).stat().st_size > 200, name
        assert name in stdout
    assert "\\begin{tabular}" in (root / "paper" / "table1.tex").read_text()


def test_summary_numbers_carry_12_significant_digits_so_the_file_is_the_same_on_any_cpu(report):
    def floats(value):
        if isinstance(value, float):
            yield value
        elif isinstance(value, dict):
            for v in value.values():
                yield from floats(v)
        elif isinstance(value, list):
            for v in value:
                yield from floats(v)

    numbers = list(floats(_summary(report[0])))
    assert len(numbers) > 100
    assert all(x == float(f"{x:.12g}") for x in numbers if x == x)
    assert any(x != float(f"{x:.6g}") for x in numbers)  # cut at 12 digits, not fewer


def test_table1_aggregates_every_method_over_the_datasets_all_share_at_the_paper_eps(report):
    root, jobs, _ = report
    summary = _summary(root)
    assert summary["table1"]["datasets"] == ["walker2d-expert"] and summary["table_eps"] == 0.05
    cql = [j for j in jobs.values() if j.algo == "cql"]
    for evaluation, (attack, eps) in (("clean", ("clean", 0.0)), ("critic@0.05", ("critic", 0.05))):
        expected = scipy_stats.trim_mean([_score(j, attack, eps) for j in cql], 0.25)
        assert summary["table1"]["methods"]["CQL"][evaluation]["iqm"]["value"] == pytest.approx(expected)
    assert set(summary["table1"]["methods"]["CQL"]) == {"clean", "random@0.05", "critic@0.05",
                                                        "worst@0.05"}  # one radius
    table = (root / "paper" / "table1.md").read_text()
    clean = summary["table1"]["methods"]["CQL"]["clean"]["iqm"]["value"]
    attacked = summary["table1"]["methods"]["CQL"]["critic@0.05"]["iqm"]["value"]
    assert f"({100 * (attacked / clean - 1):+.0f}%)" in table


def test_the_aggregate_compares_the_methods_covering_every_dataset_per_type_and_overall(report):
    root, _, _ = report
    summary = _summary(root)
    assert "CQL" not in summary["aggregate"]["methods"] and len(summary["aggregate"]["methods"]) == 2
    assert set(summary["aggregate"]["groups"]) == {"expert", "medium-replay", "overall"}
    expert = summary["aggregate"]["groups"]["expert"]["TD3+BC"]["clean"]
    expected = [60.0 + 10 * DATASETS.index(d) + s for d in ("hopper-expert", "walker2d-expert") for s in SEEDS]
    assert expert["mean"]["value"] == pytest.approx(np.mean(expected))
    for metric in ("iqm", "mean", "median"):
        assert expert[metric]["low"] <= expert[metric]["value"] <= expert[metric]["high"]


def test_lambda_is_selected_on_attacked_scores_and_the_held_out_variant_leaves_seed_0_out(report):
    root, _, _ = report
    defended = "TD3+BC + actor defense (actor)"
    assert set(_summary(root)["lambda"][defended].values()) == {1.0}  # better on seeds 1 and 2
    held_out = _summary(root, "held-out")
    assert set(held_out["lambda"][defended].values()) == {0.1}  # better on seed 0, which chooses
    assert held_out["per_task"][defended]["hopper-expert"]["clean"]["runs"] == 2


def test_a_fixed_lambda_reports_every_defense_at_it_whatever_the_scores(report):
    root, jobs, _ = report
    summary = _summary(root, "fixed")
    defended = "TD3+BC + actor defense (actor)"
    assert summary["lambda_selection"] == "fixed" and summary["protocol"]["lambda_fixed"] == 0.1
    assert set(summary["lambda"][defended].values()) == {0.1} and set(summary["lambda"]["TD3+BC"].values()) == {0.0}
    at = [j for j in jobs.values() if j.defense != "none" and j.lam == 0.1 and j.dataset == "hopper-expert"]
    assert summary["per_task"][defended]["hopper-expert"]["critic@0.05"]["mean"] == pytest.approx(
        np.mean([_score(j, "critic", 0.05) for j in at]))
    assert summary["per_task"][defended]["hopper-expert"]["critic@0.05"]["runs"] == 3  # no seed left out
    caption = "lambda 0.1, 1 (0.1 fixed for every defense; 1 only in lambda.md)"
    for name in ("table1.md", "per_task.md", "claims.md", "lambda.md"):
        assert caption in (root / "fixed" / name).read_text(), name


def _runs_of(jobs, dataset: str, lam: float, attack: str, eps: float) -> np.ndarray:
    chosen = sorted((j for j in jobs.values() if j.defense != "none" and j.lam == lam and j.dataset == dataset),
                    key=lambda j: j.seed)
    return np.array([_score(j, attack, eps) for j in chosen])


def test_lambda_md_sets_every_lambda_beside_the_reported_one_with_welchs_ci_over_seeds(report):
    """Each selection's lambda.md has both lambdas of the actor defense on each dataset; the one the other
    tables report is marked, and the other's difference from it is Welch's (scipy's, computed here)."""
    root, jobs, _ = report
    for folder, reported, other in (("paper", 1.0, 0.1), ("fixed", 0.1, 1.0), ("held-out", 0.1, 1.0)):
        entries = _summary(root, folder)["lambda_sensitivity"]
        assert [(e["method"], e["dataset"]) for e in entries] == [
            ("TD3+BC + actor defense (actor)", d) for d in sorted(DATASETS)], folder
        for entry in entries:
            assert entry["reported"] == reported
            rows = {r["lambda"]: r for r in entry["lambdas"]}
            assert rows[reported]["reported"] and not rows[other]["reported"] and not rows[reported]["difference"]
            assert rows[other]["runs"] == rows[reported]["runs"] == 3  # every seed, also under first-seed
            x = _runs_of(jobs, entry["dataset"], other, "critic", 0.1)
            y = _runs_of(jobs, entry["dataset"], reported, "critic", 0.1)
            expected = scipy_stats.ttest_ind(x, y, equal_var=False).confidence_interval()
            got = rows[other]["difference"]["critic@0.1"]
            assert got["value"] == pytest.approx(x.mean() - y.mean())
            assert (got["low"], got["high"]) == pytest.approx((expected.low, expected.high))
            assert got["shown"] == (expected.low > 0 or expected.high < 0)
            assert rows[other]["scores"]["critic@0.1"]["mean"] == pytest.approx(x.mean())
    text = (root / "paper" / "lambda.md").read_text()
    assert "| 1 (reported) | 3 |" in text and "| 0.1 | 3 |" in text and "Difference from lambda 1" in text
    from orad import paper

    row = paper.appendix_by_dataset()[("actor", "walker2d-expert")]
    walker = next(e for e in _summary(root)["lambda_sensitivity"] if e["dataset"] == "walker2d-expert")
    assert walker["paper"]["clean"] == {"mean": row.values["clean"], "std": row.std["clean"]}
    for r in walker["lambdas"]:  # each lambda against the paper's row: Welch's t interval, by hand
        x = _runs_of(jobs, "walker2d-expert", r["lambda"], "critic", 0.05)
        mean, std = row.values["critic"], row.std["critic"]
        parts = [np.var(x, ddof=1) / len(x), std ** 2 / 5]
        freedom = sum(parts) ** 2 / (parts[0] ** 2 / (len(x) - 1) + parts[1] ** 2 / 4)
        half = scipy_stats.t.ppf(0.975, freedom) * np.sqrt(sum(parts))
        got = r["paper_difference"]["critic@0.05"]
        assert (got["value"], got["low"], got["high"]) == pytest.approx(
            (x.mean() - mean, x.mean() - mean - half, x.mean() - mean + half))
        assert "critic@0.1" not in r["paper_difference"]  # the paper has eps 0.05 only
    assert "Difference from the paper's row" in text
    assert f"| the paper (searched) | 5 | {row.values['clean']:.2f} +- {row.std['clean']:.2f} |" in text


def test_a_fixed_lambda_no_run_was_trained_at_leaves_the_defense_out_and_says_so(report, tmp_path):
    root, _, _ = report
    done = run_cli("report", str(root / "results.sqlite"), "--out", str(tmp_path), "--reps", "300",
                   "--lambda", "5")
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["lambda"]) == {"TD3+BC", "CQL"}
    assert summary["protocol"]["not_at_lambda"] == [
        f"TD3+BC + actor defense (actor) on {d} (trained at lambda 0.1, 1)" for d in sorted(DATASETS)]
    assert "Left out, not trained at lambda 5: TD3+BC + actor defense (actor) on hopper-expert" in (
        tmp_path / "table1.md").read_text()
    assert len(summary["lambda_sensitivity"]) == 3
    assert "No lambda of this cell is reported in the other tables" in (tmp_path / "lambda.md").read_text()


def test_the_held_out_selection_leaves_out_a_cell_with_seed_0_alone_and_refuses_a_store_of_them(tmp_path):
    """first-seed chooses lambda on seed 0 and reports the other seeds: a cell with seed 0 alone has nothing to
    report (it once gave a table of dashes and NaN warnings), so it is left out and named; all such: an error."""
    from orad.report_data import collect, protocol_caption

    jobs = [TrainJob("td3bc", "hopper-medium", "none", "", 0.0, s, 1000) for s in (0, 1)]
    jobs.append(TrainJob("td3bc", "hopper-medium", "actor", "actor", 1.0, 0, 1000))
    store = Store(tmp_path / "seeds.sqlite")
    store.add_jobs("seeds", jobs)
    while (job := store.claim()) is not None:
        store.record_eval(job.key, "clean", 0.0, 2, 900.0, [30.0, 31.0], 0.5)
        store.record_eval(job.key, "critic", 0.05, 2, 600.0, [20.0, 21.0], 0.5)
        store.finish(job.key, 1.0, 1000.0, "nowhere", None)
    store.close()
    data = collect(tmp_path / "seeds.sqlite", select="first-seed")
    assert list(data.cells) == ["TD3+BC"] and list(data.cells["TD3+BC"]["hopper-medium"].runs) == [1]
    assert data.protocol["only_seed_0"] == ["TD3+BC + actor defense (actor) on hopper-medium"]
    assert "Left out, only seed 0 finished" in protocol_caption(data.protocol)
    assert "only_seed_0" not in collect(tmp_path / "seeds.sqlite").protocol  # the other selections report seed 0

    lone = Store(tmp_path / "lone.sqlite")
    lone.add_jobs("lone", jobs[2:])
    job = lone.claim()
    lone.record_eval(job.key, "clean", 0.0, 2, 900.0, [30.0, 31.0], 0.5)
    lone.finish(job.key, 1.0, 1000.0, "nowhere", None)
    lone.close()
    done = run_cli("report", str(tmp_path / "lone.sqlite"), "--out", str(tmp_path / "out"), "--select", "first-seed")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "only seed 0 has finished for TD3+BC + actor defense (actor) on hopper-medium" in done.stderr
    assert not (tmp_path / "out").exists()


def test_robustness_curves_fall_with_eps_and_the_defense_improves_under_attack(report):
    root, _, _ = report
    summary = _summary(root)
    for method, curves in summary["robustness"].items():
        values = [p["iqm"]["value"] for p in curves["critic"]]
        assert [p["eps"] for p in curves["critic"]] == [0.0, 0.05, 0.1]
        assert values[0] > values[1] > values[2], method
    improvement = summary["improvement"]["TD3+BC + actor defense (actor)"]
    assert improvement["against"] == "TD3+BC"
    assert improvement["attacked"]["value"] > 0.9 and 0.3 < improvement["clean"]["value"] < 0.7  # equal when clean


def test_per_dataset_effects_are_the_iqm_difference_over_the_papers_attacks_with_a_ci_that_decides_the_sign(report):
    root, jobs, _ = report
    summary = _summary(root)
    defended = "TD3+BC + actor defense (actor)"
    assert summary["improvement_attacks"] == ["random@0.05", "critic@0.05"]  # the paper's four the store has
    effects = summary["improvement"][defended]["per_dataset"]
    assert set(effects) == set(DATASETS)
    for dataset in DATASETS:
        for label, evals in (("attacked", [("random", 0.05), ("critic", 0.05)]), ("clean", [("clean", 0.0)])):
            runs = {kind: [j for j in jobs.values() if j.dataset == dataset and j.algo == "td3bc"
                           and j.defense == kind and j.lam in (0.0, 1.0)] for kind in ("actor", "none")}
            x, y = (scipy_stats.trim_mean([_score(j, a, e) for j in runs[k] for a, e in evals], 0.25)
                    for k in ("actor", "none"))
            e = effects[dataset][label]
            assert (e["x"], e["y"]) == (pytest.approx(x), pytest.approx(y))
            d = e["difference"]
            assert d["value"] == pytest.approx(x - y) and d["low"] <= d["value"] <= d["high"]
            # the defense keeps 70% (seed 0: 40%) more of the clean score under attack; clean scores are equal
            assert e["shown"] == ("higher" if label == "attacked" else "no difference shown"), (dataset, label)
            # over seeds: each seed's mean over the pooled evaluations, Welch's interval of the difference (scipy's)
            per_seed = {k: [np.mean([_score(j, a, ev) for a, ev in evals]) for j in sorted(runs[k], key=lambda j: j.seed)]
                        for k in ("actor", "none")}
            w = e["seeds_difference"]
            assert w["value"] == pytest.approx(np.mean(per_seed["actor"]) - np.mean(per_seed["none"]))
            if label == "attacked":  # seed 0 gains 4 points, seeds 1 and 2 gain 7: the t interval is (0.07, 11.9)
                welch = scipy_stats.ttest_ind(per_seed["actor"], per_seed["none"], equal_var=False)
                assert [w["low"], w["high"]] == pytest.approx(list(welch.confidence_interval(0.95)))
                assert 0 < w["low"] < 1  # wider than the bootstrap's, just above 0
                assert e["shown_over_seeds"] == "higher" and w["high"] - w["low"] > d["high"] - d["low"]
            else:  # equal clean scores, seed by seed: no spread in the difference, nothing shown
                assert w["value"] == pytest.approx(0) and e["shown_over_seeds"] == "no difference shown"
    table = (root / "paper" / "improvement.md").read_text()
    d = effects["hopper-expert"]["attacked"]["difference"]
    assert f"| {defended} | TD3+BC | hopper-expert | " in table
    w = effects["hopper-expert"]["attacked"]["seeds_difference"]
    assert (f"{d['value']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}] | higher | "
            f"{w['value']:+.2f} [{w['low']:+.2f}, {w['high']:+.2f}] | higher |") in table


def test_per_attack_effects_are_welchs_over_seeds_with_a_bonferroni_ci_and_set_against_the_papers_appendix(report):
    from orad import paper

    root, jobs, _ = report
    summary = _summary(root)
    defended = "TD3+BC + actor defense (actor)"
    appendix = {(r.defense, r.datasets[0]): r for r in paper.appendix_rows()}
    for dataset in DATASETS:
        per_attack = summary["improvement"][defended]["per_dataset"][dataset]["per_attack"]
        assert set(per_attack) == {"random@0.05", "critic@0.05"}
        for name, c in per_attack.items():
            attack = name.split("@")[0]
            per_seed = {k: [_score(j, attack, 0.05) for j in sorted(jobs.values(), key=lambda j: j.seed)
                            if j.dataset == dataset and j.algo == "td3bc" and j.defense == k and j.lam in (0.0, 1.0)]
                        for k in ("actor", "none")}
            welch = scipy_stats.ttest_ind(per_seed["actor"], per_seed["none"], equal_var=False)
            assert c["difference"]["value"] == pytest.approx(np.mean(per_seed["actor"]) - np.mean(per_seed["none"]))
            # two attacks in the store: each contrast at 1 - 0.05 / 2, scipy's interval at that level
            assert c["level"] == pytest.approx(0.975)
            assert [c["difference"]["low"], c["difference"]["high"]] == pytest.approx(list(welch.confidence_interval(0.95)))
            assert [c["corrected"]["low"], c["corrected"]["high"]] == pytest.approx(list(welch.confidence_interval(0.975)))
            assert c["corrected"]["low"] < c["difference"]["low"]
            # seed 0 keeps 0.4 of the drop back, seeds 1 and 2 0.7 (random@0.05's drop is 5, critic@0.05's 15)
            shown = "higher" if c["corrected"]["low"] > 0 else "no difference shown"
            assert c["shown"] == shown
            # the paper's side: its appendix rows of this dataset, and orad's effect minus the paper's
            ours, theirs = appendix[("actor", dataset)], appendix[("none", dataset)]
            p = c["paper"]
            assert (p["x"], p["y"]) == (ours.values[attack], theirs.values[attack])
            assert p["difference"]["value"] == pytest.approx(ours.values[attack] - theirs.values[attack])
            assert p["difference"]["low"] < p["difference"]["value"] < p["difference"]["high"]
            gap = p["gap"]
            assert gap["value"] == pytest.approx(c["difference"]["value"] - p["difference"]["value"])
            assert p["differs"] == ("differs" if gap["low"] > 0 or gap["high"] < 0 else "no difference shown")
    # critic@0.05: the seeds gain 6, 10.5, 10.5 (mean 9.0): Welch's 95% CI
    # (+1.07, +16.93) excludes 0, the corrected 97.5% one (-1.98, +19.98) does not, and the corrected one decides
    c = summary["improvement"][defended]["per_dataset"]["walker2d-expert"]["per_attack"]["critic@0.05"]
    assert c["difference"]["value"] == pytest.approx(9.0) and c["difference"]["low"] == pytest.approx(1.0654, abs=1e-3)
    assert c["corrected"]["low"] == pytest.approx(-1.9828, abs=1e-3) and c["shown"] == "no difference shown"
    table = (root / "paper" / "improvement.md").read_text()
    assert "## Per dataset and attack" in table and "Bonferroni: 97.5% each" in table
    assert (f"| {defended} | TD3+BC | walker2d-expert | critic@0.05 | {c['x']:.2f} / {c['y']:.2f} | "
            f"{c['difference']['value']:+.2f} [{c['difference']['low']:+.2f}, {c['difference']['high']:+.2f}] | "
            f"[{c['corrected']['low']:+.2f}, {c['corrected']['high']:+.2f}] | no difference shown | ") in table


def test_training_cost_is_hours_per_500k_steps_from_the_stored_rates(report):
    root, _, _ = report
    cost = _summary(root)["training_cost"]
    assert cost["TD3+BC"]["hours_per_500k"] == pytest.approx(500_000 / 300 / 3600)
    assert cost["TD3+BC + actor defense (actor)"]["updates_per_s"] == pytest.approx(300 / 1.3)
    # per machine: the 6 runs of seeds 0 and 1 on "CPU A", seed 2's 3 recorded nowhere; never pooled unsaid
    machines = cost["TD3+BC"]["machines"]
    assert {k: v["runs"] for k, v in machines.items()} == {"CPU A (family 6, model 85), 1 of 2 cores": 6,
                                                           "not recorded": 3}
    table = (report[0] / "paper" / "training_cost.md").read_text()
    assert "| TD3+BC | CPU A (family 6, model 85), 1 of 2 cores | 6 | 300.0 |" in table
    assert "| TD3+BC | not recorded | 3 | 300.0 |" in table and "Compare methods within one machine" in table


def test_a_store_without_finished_runs_or_with_bad_options_is_refused(tmp_path):
    empty = tmp_path / "empty.sqlite"
    Store(empty).close()
    for args in ([str(empty)], [str(tmp_path / "missing.sqlite")], [str(empty), "--reps", "5"],
                 [str(empty), "--lambda", "1", "--select", "paper"]):
        done = run_cli("report", *args, "--out", str(tmp_path / "out"))
        assert done.returncode == 2 and "orad: error:" in done.stderr and "Traceback" not in done.stderr


def test_runs_of_one_dataset_name_on_two_builds_are_not_pooled(tmp_path):
    jobs = [TrainJob("td3bc", "hopper-medium", "none", "", 0.0, s, 1000) for s in (0, 1)]
    store = Store(tmp_path / "mixed.sqlite")
    store.add_jobs("mixed", jobs)
    for version, sha in ((1, "a" * 64), (2, "b" * 64)):  # seed 0 on zoo v1's build, seed 1 on zoo v2's
        job = store.claim()
        store.record_eval(job.key, "clean", 0.0, 2, 900.0, [30.0, 31.0], 0.5)
        store.finish(job.key, 1.0, 1000.0, "nowhere", None, {"source": "hopper-medium", "transitions": 1000,
                                                             "sha256": sha, "zoo_version": version})
    store.close()
    done = run_cli("report", str(tmp_path / "mixed.sqlite"), "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    assert "runs on hopper-medium trained on 2 different builds of it (zoo v1 (sha256 aaaaaaaaaaaa), zoo v2" in done.stderr
    assert not (tmp_path / "out" / "table1.md").exists()


def test_builds_of_one_zoo_entry_on_two_cpus_are_pooled_and_named_in_the_caption(tmp_path):
    jobs = [TrainJob("td3bc", "hopper-medium", "none", "", 0.0, s, 1000) for s in (0, 1)]
    store = Store(tmp_path / "two-cpus.sqlite")
    store.add_jobs("two-cpus", jobs)
    for sha in ("a" * 64, "b" * 64):  # one zoo entry, built on two machines: other bytes, the same protocol
        job = store.claim()
        store.record_eval(job.key, "clean", 0.0, 2, 900.0, [30.0, 31.0], 0.5)
        store.finish(job.key, 1.0, 1000.0, "nowhere", None, {"source": "hopper-medium", "transitions": 1000,
                                                             "sha256": sha, "zoo_version": 2, "zoo_digest": "d" * 64})
    store.close()
    done = run_cli("report", str(tmp_path / "two-cpus.sqlite"), "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    table = (tmp_path / "out" / "table1.md").read_text()
    assert "Runs on hopper-medium (2 builds) trained on builds of the same zoo entry made on different CPUs" in table


def test_a_new_report_replaces_the_old_one_and_leaves_other_files_alone(tmp_path):
    """A store with clean scores and no learning curve has no robustness curve or learning-curve figure to
    draw: the older report's figures of those names are removed, not left beside the new tables; a README in
    the folder is kept and not named as written."""
    jobs = [TrainJob("td3bc", "hopper-medium", "none", "", 0.0, s, 1000) for s in (0, 1)]
    store = Store(tmp_path / "clean.sqlite")
    store.add_jobs("clean", jobs)
    while (job := store.claim()) is not None:
        store.record_eval(job.key, "clean", 0.0, 2, 900.0, [30.0, 31.0], 0.5)
        store.finish(job.key, 1.0, 1000.0, "nowhere", None)
    store.close()
    out = tmp_path / "out"
    out.mkdir()
    for name in ("README.md", "robustness.png", "learning_curves.png"):
        (out / name).write_text("from before")
    done = run_cli("report", str(tmp_path / "clean.sqlite"), "--out", str(out), "--reps", "100")
    assert done.returncode == 0, done.stderr
    assert (out / "README.md").read_text() == "from before" and "README.md" not in done.stdout
    assert not (out / "robustness.png").exists() and not (out / "learning_curves.png").exists()
    assert (out / "table1.md").is_file() and "table1.md" in done.stdout


def test_the_worst_case_column_is_each_runs_lowest_score_over_the_attacks(report):
    root, jobs, _ = report
    per_task = _summary(root)["per_task"]["TD3+BC"]["walker2d-expert"]
    undefended = [j for j in jobs.values() if j.algo == "td3bc" and j.defense == "none" and j.dataset == "walker2d-expert"]
    worst = [min(_score(j, a, 0.1) for a in ("random", "critic")) for j in undefended]
    assert per_task["worst@0.1"]["mean"] == pytest.approx(np.mean(worst))
    assert "worst@0.05" in (root / "paper" / "table1.md").read_text()
    # the std is numpy's (ddof 0), and the table says so: the paper's appendix std may be the sample one
    assert per_task["worst@0.1"]["std"] == pytest.approx(np.std(worst)) != pytest.approx(np.std(worst, ddof=1))
    assert "the std with ddof 0" in (root / "paper" / "per_task.md").read_text()


def test_paper_comparison_sets_each_cell_against_the_papers_own_row(report):
    """hopper-expert and walker2d-expert are in the paper's appendix: each (method, dataset, evaluation) cell
    carries the paper's number from orad.paper and orad's mean; the subset row compares with the paper's mean
    over exactly these datasets; Table 1 (three walker2d datasets) is not compared and says why."""
    from orad import paper

    root, jobs, _ = report
    comparison = _summary(root)["paper_comparison"]
    cells = {(c["method"], c["dataset"], c["evaluation"]): c for c in comparison["per_dataset"]}
    walker = cells[("TD3+BC", "walker2d-expert", "critic@0.05")]
    row = next(r for r in paper.appendix_rows() if r.defense == "none" and r.datasets == ("walker2d-expert",))
    assert walker["paper"] == row.values["critic"] == 67.27
    scores = [_score(j, "critic", 0.05) for j in jobs.values()
              if j.algo == "td3bc" and j.defense == "none" and j.dataset == "walker2d-expert"]
    assert walker["orad"]["value"] == pytest.approx(np.mean(scores))
    assert walker["orad_change"] == pytest.approx(np.mean(scores) / np.mean(
        [_score(j, "clean", 0.0) for j in jobs.values()
         if j.algo == "td3bc" and j.defense == "none" and j.dataset == "walker2d-expert"]) - 1)
    assert "same direction" in walker["verdict"]
    # The paper's own 95% CI of its 5-seed mean: 67.27 +- t(0.975, 4) 8.77 / sqrt(5), t(0.975, 4) = 2.7764451.
    assert walker["paper_ci"] == pytest.approx([67.27 - 2.7764451 * 8.77 / 5 ** 0.5, 67.27 + 2.7764451 * 8.77 / 5 ** 0.5])
    # Whether orad and the paper differ: Welch's two-sample test from both sides' seeds, against scipy's own
    undefended = [c for c in comparison["per_dataset"] if c["method"] == "TD3+BC"]
    for cell in undefended:
        attack, _, eps = cell["evaluation"].partition("@")
        mine = [_score(j, attack, float(eps or 0)) for j in jobs.values()
                if (j.algo, j.defense, j.dataset) == ("td3bc", "none", cell["dataset"])]
        test = scipy_stats.ttest_ind_from_stats(np.mean(mine), np.std(mine, ddof=1), len(mine), cell["paper"],
                                                cell["paper_std"], 5, equal_var=False)
        d = cell["difference"]
        assert d["value"] == pytest.approx(np.mean(mine) - cell["paper"])
        assert (d["low"] > 0 or d["high"] < 0) == (test.pvalue < 0.05), cell
        assert cell["verdict"].endswith("differs" if test.pvalue < 0.05 else "no difference shown"), cell
        half = scipy_stats.t.ppf(0.975, d["freedom"]) * d["value"] / test.statistic  # the t statistic is d / se
        assert [d["low"], d["high"]] == pytest.approx([d["value"] - abs(half), d["value"] + abs(half)])
    verdicts = {c["verdict"].rsplit("; ", 1)[-1] for c in comparison["per_dataset"]}
    assert undefended and verdicts <= {"orad higher: differs", "orad lower: differs", "no difference shown"}
    for cell in comparison["subset"]:  # a mean of means: its difference is of the two centres shown
        assert cell["difference"]["value"] == pytest.approx(cell["orad"]["value"] - cell["paper"])
    subset = [c for c in comparison["subset"] if c["method"] == "TD3+BC"]
    datasets = ["hopper-expert", "walker2d-expert", "walker2d-medium-replay"]
    assert subset and subset[0]["datasets"] == datasets
    assert subset[0]["paper"] == pytest.approx(paper.appendix_mean("none", datasets)["clean"])
    assert any("Table 1" in line and "walker2d-medium-expert" in line for line in comparison["not_compared"])
    text = (root / "paper" / "paper_comparison.md").read_text()
    assert "67.27 +- 8.77" in text and "Protocol: training steps" in text
    attacked = [c["verdict"] for c in comparison["per_dataset"] if c["evaluation"] != "clean"]
    higher, lower = (sum(v.endswith(f"orad {w}: differs") for v in attacked) for w in ("higher", "lower"))
    assert higher + lower > 0 and (f"Attacked cells with Welch's test: {len(attacked)}, of which {higher + lower} "
                                   f"differ ({higher} orad higher, {lower} orad lower)") in text
    # the at-a-glance grid holds each cell's difference, named where it differs, and nothing else
    glance = text[text.index("## At a glance"):text.index("## Per dataset")].splitlines()
    header = next(line for line in glance if line.startswith("| method | dataset |")).strip("| ").split(" | ")
    grid = {tuple(row[:2]): dict(zip(header[2:], row[2:])) for row in
            (line.strip("| ").split(" | ") for line in glance
             if line.startswith("| ") and "---" not in line and not line.startswith("| method |"))}
    for c in comparison["per_dataset"]:
        word = c["verdict"].rsplit("; ", 1)[-1]
        named = {"orad higher: differs": " higher", "orad lower: differs": " lower"}.get(word, "")
        entry = f"{c['difference']['value']:+.1f}{named}" if "difference" in c else "-"
        assert grid[(c["method"], c["dataset"])][c["evaluation"]] == entry, c
    assert len(grid) == len({(c["method"], c["dataset"]) for c in comparison["per_dataset"]}) > 1
    assert "Protocol: training steps TD3+BC 1k; CQL 1k" in (root / "paper" / "table1.md").read_text()


def test_a_cells_direction_is_claimed_only_where_both_changes_from_clean_are_shown():
    """orad's change from clean is the paired t test over its runs (scipy's ttest_rel), the paper's Welch's from
    its row's mean and std (ttest_ind_from_stats); a side is called up or down only where its 95% CI excludes 0,
    so 'same direction' and 'OPPOSITE direction' need both changes shown."""
    from orad import paper
    from orad.report_data import Cell
    from orad.report_paper import _direction, orad_change_test, paper_change_test
    from orad.stats import Estimate

    clean = {0: 80.0, 1: 70.0, 2: 90.0}
    attacked = {"critic@0.05": {0: 71.0, 1: 64.0, 2: 79.0},  # -9, -6, -11: shown (p ~ 0.03)
                "random@0.05": {0: 82.0, 1: 66.0, 2: 90.5}}  # +2, -4, +0.5: not shown
    cells = {"d": Cell(lam=1.0, scores={"clean": clean, **attacked})}
    for name, scores in attacked.items():
        change = orad_change_test(cells, name, ["d"])
        test = scipy_stats.ttest_rel(list(scores.values()), list(clean.values()))
        assert change.value == pytest.approx(np.mean(list(scores.values())) - np.mean(list(clean.values())))
        assert change.excludes_zero == (test.pvalue < 0.05), name
        half = scipy_stats.t.ppf(0.975, 2) * change.value / test.statistic
        assert [change.low, change.high] == pytest.approx([change.value - abs(half), change.value + abs(half)])
    one_run = {"d": Cell(lam=1.0, scores={"clean": {0: 80.0}, "critic@0.05": {0: 71.0}})}
    assert orad_change_test(one_run, "critic@0.05", ["d"]) is None
    for defense, dataset, attack in (("none", "walker2d-expert", "critic"), ("none", "hopper-expert", "random")):
        row = next(r for r in paper.appendix_rows() if r.defense == defense and r.datasets == (dataset,))
        change = paper_change_test([row], attack)
        test = scipy_stats.ttest_ind_from_stats(row.values[attack], row.std[attack], 5, row.values["clean"],
                                                row.std["clean"], 5, equal_var=False)
        assert change.value == pytest.approx(row.values[attack] - row.values["clean"])
        assert change.excludes_zero == (test.pvalue < 0.05), (dataset, attack)
    down, up, neither = Estimate(-5.0, -8.0, -2.0), Estimate(4.0, 1.0, 7.0), Estimate(-1.0, -3.0, 1.0)
    assert _direction(down, down) == "same direction" and _direction(up, down) == "OPPOSITE direction"
    assert _direction(down, neither) == "paper down, orad's change not shown"
    assert _direction(neither, up) == "orad up, paper's change not shown"
    assert _direction(neither, neither) == "neither change shown"
    assert _direction(down, None) == "paper down" and _direction(neither, None) == "paper's change not shown"


def test_the_papers_interval_of_a_mean_of_means_covers_its_true_value_95_percent_of_the_time():
    """paper_interval from 5-seed means +- sample stds: one dataset gives the textbook t interval; equal stds over
    k datasets give t(4k) s / sqrt(5k) (the pooled case); and for unequal spreads its coverage of the true mean
    of means, simulated, is 95% within the simulation's noise (Welch-Satterthwaite is an approximation)."""
    from orad.report_paper import paper_interval

    low, high = paper_interval([67.27], [8.77])
    assert (high - low) / 2 == pytest.approx(scipy_stats.t.ppf(0.975, 4) * 8.77 / 5 ** 0.5)
    low, high = paper_interval([10.0, 20.0, 30.0], [4.0, 4.0, 4.0])
    assert (low + high) / 2 == pytest.approx(20.0)
    assert (high - low) / 2 == pytest.approx(scipy_stats.t.ppf(0.975, 12) * 4.0 / 15 ** 0.5)
    rng = np.random.default_rng(0)
    truth, spread = np.array([30.0, 100.0, 60.0]), np.array([2.0, 20.0, 8.0])
    samples = rng.normal(truth, spread, (4000, 5, 3))  # trials x seeds x datasets
    means, stds = samples.mean(axis=1), samples.std(axis=1, ddof=1)
    covered = [lo <= truth.mean() <= hi for lo, hi in (paper_interval(list(m), list(s)) for m, s in zip(means, stds))]
    assert np.mean(covered) == pytest.approx(0.95, abs=0.015)  # 4000 trials: the binomial sd is 0.0034


def test_the_difference_from_the_paper_is_welchs_and_covers_the_true_difference_95_percent_of_the_time():
    """difference_interval, orad's 3 seeds per dataset against the paper's 5-seed means +- sample stds: on one
    dataset it is Welch's two-sample interval (scipy's test agrees on both sides of 0); over several datasets its
    coverage of the true difference of the means of means, simulated, is 95% within the simulation's noise."""
    from orad.report_paper import difference_interval

    for ours, theirs in (([50.0, 53.0, 58.0], 60.0), ([50.0, 53.0, 58.0], 70.0)):
        d, low, high, freedom = difference_interval(np.array([ours]).T, [theirs], [6.0])
        test = scipy_stats.ttest_ind_from_stats(np.mean(ours), np.std(ours, ddof=1), 3, theirs, 6.0, 5,
                                                equal_var=False)
        assert d == pytest.approx(np.mean(ours) - theirs) and (low > 0 or high < 0) == (test.pvalue < 0.05)
        half = scipy_stats.t.ppf(0.975, freedom) * abs(d / test.statistic)
        assert [low, high] == pytest.approx([d - half, d + half])
    _, low, high, _ = difference_interval(np.array([[50.0, 53.0, 58.0]]).T, [60.0], [6.0])
    assert low < 0 < high  # 6.3 apart, with these spreads: no difference shown
    _, low, high, _ = difference_interval(np.array([[50.0, 53.0, 58.0]]).T, [70.0], [6.0])
    assert high < 0  # 16.3 apart: orad lower
    rng = np.random.default_rng(1)
    truth_ours, truth_paper = np.array([30.0, 100.0, 60.0]), np.array([35.0, 90.0, 61.0])
    spread_ours, spread_paper = np.array([3.0, 15.0, 6.0]), np.array([2.0, 20.0, 8.0])
    covered = []
    for _ in range(3000):
        ours = rng.normal(truth_ours, spread_ours, (3, 3))  # seeds x datasets
        theirs = rng.normal(truth_paper, spread_paper, (5, 3))
        _, low, high, _ = difference_interval(ours, list(theirs.mean(axis=0)), list(theirs.std(axis=0, ddof=1)))
        covered.append(low <= truth_ours.mean() - truth_paper.mean() <= high)
    assert np.mean(covered) == pytest.approx(0.95, abs=0.02)  # 3000 trials: the binomial sd is 0.004


def test_each_undefended_algorithm_is_set_against_td3bc_clean_under_attack_and_by_its_drop_over_seeds(tmp_path):
    """algorithms.md: IQL against TD3+BC on two datasets, each comparison Welch's over seeds (scipy's interval),
    pooled over the datasets by Satterthwaite's parts (by hand here). IQL starts 4 points lower but loses ~20 fewer
    under attack: lower clean, higher attacked and a smaller drop, all shown. A defended TD3+BC method is not an
    algorithm of its own and stays out."""
    from orad import report, report_algorithms
    from orad.report_data import collect

    datasets, level = ["hopper-expert", "walker2d-expert"], 1 - 0.05 / 3  # random, critic and the worst case

    def score(job, attack, eps=0.05):
        offset = {0: -1.0, 1: 0.5, 2: 2.0}[job.seed] + 3 * (job.dataset == datasets[1])
        clean = 90.0 + offset - (4.0 + job.seed % 2 if job.algo == "iql" else 0.0)
        if attack == "clean":
            return clean
        drop = (10.0 + job.seed if job.algo == "iql" else 30.0 + 2 * job.seed) * (1.5 if attack == "critic" else 1)
        return clean - drop * eps / 0.05

    jobs = [TrainJob(a, d, "none", "", 0.0, s, 1000) for a in ("td3bc", "iql") for d in datasets for s in SEEDS]
    jobs += [TrainJob("td3bc", datasets[0], "actor", "actor", 1.0, s, 1000) for s in SEEDS]
    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("algorithms", jobs)
    while (job := store.claim()) is not None:
        for attack, eps in (("clean", 0.0), ("random", 0.05), ("critic", 0.05), ("random", 0.1), ("critic", 0.1)):
            value = score(job, attack, eps)
            store.record_eval(job.key, attack, eps, 2, value * 30, [value - 1, value + 1], 0.5)
        store.finish(job.key, 10.0, 100.0, "nowhere", [])
    store.close()
    data = collect(tmp_path / "results.sqlite")
    compared = report_algorithms.compare(data, report.per_dataset_attacks(data))
    assert compared["attacks"] == ["random@0.05", "critic@0.05"]  # pooled: the table eps alone
    assert compared["against"] == "TD3+BC" and list(compared["methods"]) == ["IQL"]
    entry = compared["methods"]["IQL"]
    assert entry["datasets"] == datasets

    def seeds(algo, dataset, value):
        return np.array([value(j) for j in sorted((j for j in jobs if (j.algo, j.dataset, j.defense) ==
                                                   (algo, dataset, "none")), key=lambda j: j.seed)])

    measures = {"clean": lambda j: score(j, "clean"),
                "attacked": lambda j: (score(j, "random") + score(j, "critic")) / 2,
                "drop": lambda j: (score(j, "random") + score(j, "critic")) / 2 - score(j, "clean")}
    for label, measure in measures.items():
        strata = [(seeds("iql", d, measure), seeds("td3bc", d, measure)) for d in datasets]
        for d, (x, y) in zip(datasets, strata):
            e = entry["per_dataset"][d][label]
            assert (e["x"], e["y"]) == (pytest.approx(x.mean()), pytest.approx(y.mean()))
            welch = scipy_stats.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
            assert [e["difference"]["low"], e["difference"]["high"]] == pytest.approx(list(welch))
            assert e["shown"] == {"clean": "lower", "attacked": "higher", "drop": "higher"}[label], (d, label)
        pooled = entry["pooled"][label]  # the mean over datasets of each side's mean, the parts' t interval
        x_level, y_level = np.mean([x.mean() for x, _ in strata]), np.mean([y.mean() for _, y in strata])
        parts = [np.var(v, ddof=1) / 3 / 4 for pair in strata for v in pair]
        freedom = sum(parts) ** 2 / sum(p ** 2 / 2 for p in parts)
        half = scipy_stats.t.ppf(0.975, freedom) * sum(parts) ** 0.5
        d = pooled["difference"]
        assert d["value"] == pytest.approx(x_level - y_level)
        assert [d["low"], d["high"]] == pytest.approx([x_level - y_level - half, x_level - y_level + half])
        if label != "drop":
            assert pooled["relative"]["value"] == pytest.approx(x_level / y_level - 1)
    assert set(entry["per_dataset"][datasets[0]]["per_attack"]) == {  # every eps, each with its worst case
        f"{a}@{eps}" for a in ("random", "critic", "worst") for eps in (0.05, 0.1)}
    for name, attack, eps in (("random@0.05", "random", 0.05), ("critic@0.05", "critic", 0.05),
                              ("critic@0.1", "critic", 0.1)):
        e = entry["per_dataset"][datasets[0]]["per_attack"][name]
        x, y = (seeds(a, datasets[0], lambda j: score(j, attack, eps)) for a in ("iql", "td3bc"))
        welch = scipy_stats.ttest_ind(x, y, equal_var=False).confidence_interval(level)
        assert e["level"] == pytest.approx(level)
        assert [e["difference"]["low"], e["difference"]["high"]] == pytest.approx(list(welch))
    worst = entry["pooled"]["per_attack"]["worst@0.05"]  # the critic attack is each run's worst here
    assert worst["x"] == pytest.approx(entry["pooled"]["per_attack"]["critic@0.05"]["x"])

    text = report_algorithms.render(compared, data)
    c = entry["per_dataset"]["hopper-expert"]["drop"]
    assert (f"| {c['x']:.2f} / {c['y']:.2f} | {c['difference']['value']:+.2f} [{c['difference']['low']:+.2f}, "
            f"{c['difference']['high']:+.2f}] | higher |") in text
    assert "| IQL | pooled over 2 datasets | 3 |" in text and "| IQL | walker2d-expert | worst@0.1 |" in text
    assert "TD3+BC + actor defense" not in text


def _welch_of_means(ours: np.ndarray, means: list[float], stds: list[float]) -> float:
    """By hand: the half-width of Welch's 95% CI of the difference of two means of k per-dataset means, orad's
    (seeds, k) scores against the paper's 5-seed means +- stds (Welch-Satterthwaite's degrees of freedom)."""
    k, n = len(means), ours.shape[0]
    parts = [v / n / k ** 2 for v in np.var(ours, axis=0, ddof=1)] + [sd ** 2 / 5 / k ** 2 for sd in stds]
    freedom = sum(parts) ** 2 / (sum(v ** 2 / (n - 1) for v in parts[:k]) + sum(v ** 2 / 4 for v in parts[k:]))
    return scipy_stats.t.ppf(0.975, freedom) * sum(parts) ** 0.5


def test_table1_and_the_appendix_mean_rows_are_tested_on_the_means_of_the_same_datasets(tmp_path):
    """Table 1's IQMs have no spread, so each TD3+BC cell is also tested on the means: the paper's appendix rows of
    walker2d expert, medium-expert and medium-replay against orad's mean of the same runs, Welch's CI computed
    here by hand. The expert table's MEAN row (its three tasks' mean) is compared once orad has all three expert
    datasets; the medium-expert and medium-replay tables, of which the store has walker2d alone, are not. Clean
    scores at the paper's means show no difference; critic scores 40 above them differ. CQL has no appendix."""
    from orad import paper, report_paper
    from orad.report_data import collect

    walker = ["walker2d-expert", "walker2d-medium-expert", "walker2d-medium-replay"]
    expert = ["halfcheetah-expert", "hopper-expert", "walker2d-expert"]
    rows = {d: next(r for r in paper.appendix_rows() if r.defense == "none" and r.datasets == (d,))
            for d in walker + expert}
    offsets = {0: -2.0, 1: 0.0, 2: 3.0}
    scores = {("clean", 0.0): lambda d, s: rows[d].values["clean"] + offsets[s],
              ("critic", 0.05): lambda d, s: rows[d].values["critic"] + 40.0 + 2 * offsets[s]}
    jobs = [TrainJob("td3bc", d, "none", "", 0.0, s, 1000) for d in dict.fromkeys(walker + expert) for s in SEEDS]
    jobs += [TrainJob("cql", d, "none", "", 0.0, s, 1000) for d in walker for s in SEEDS]
    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("table1", jobs)
    while (job := store.claim()) is not None:
        for (attack, eps), score in scores.items():
            value = score(job.dataset, job.seed)
            store.record_eval(job.key, attack, eps, 2, value * 30, [value - 1, value + 1], 0.5)
        store.finish(job.key, 10.0, 100.0, "nowhere", [])
    store.close()
    data = collect(tmp_path / "results.sqlite")
    comparison = report_paper.compare(data, 200)
    table1 = {(c["method"], c["evaluation"]): c for c in comparison["table1"]}
    by_type = {(c["method"], c["type"], c["evaluation"]): c for c in comparison["by_type"]}
    assert {t for _, t, _ in by_type} == {"expert"} and {m for m, _, _ in by_type} == {"TD3+BC"}
    for (attack, eps), score in scores.items():
        name = "clean" if attack == "clean" else f"{attack}@{eps}"
        for datasets, test in ((walker, table1[("TD3+BC", name)]["appendix_mean"]),
                               (expert, by_type[("TD3+BC", "expert", name)])):
            ours = np.array([[score(d, s) for d in datasets] for s in SEEDS])
            means, stds = [rows[d].values[attack] for d in datasets], [rows[d].std[attack] for d in datasets]
            assert test["paper"] == pytest.approx(np.mean(means))
            assert set(test["datasets"]) == set(datasets) and test["orad"]["value"] == pytest.approx(ours.mean())
            d, half = test["difference"], _welch_of_means(ours, means, stds)
            assert d["value"] == pytest.approx(ours.mean() - np.mean(means))
            assert [d["low"], d["high"]] == pytest.approx([d["value"] - half, d["value"] + half])
            assert test["verdict"].endswith("no difference shown" if attack == "clean" else "orad higher: differs")
    assert "appendix_mean" not in table1[("CQL", "clean")]
    lines = report_paper.render(comparison, data).splitlines()
    section = lines[next(i for i, line in enumerate(lines) if line.startswith("## Table 1")):]
    assert any(line.startswith("| TD3+BC | critic@0.05 | 43.69 | -41% |") and line.endswith("orad higher: differs |")
               for line in section)
    assert any(line.startswith("| CQL | clean | 55.84 | - |") and line.endswith("| - | - | - |") for line in section)
    mean_row = paper.appendix_mean("none", expert)["critic"]
    assert any(line.startswith(f"| TD3+BC | expert | critic@0.05 | {mean_row:.2f} |") for line in lines)


def test_the_report_of_the_committed_quick_store_compares_with_the_paper(tmp_path):
    """`orad report` on docs/results/quick/results.sqlite (a real store): paper_comparison.md with the
    paper's per-dataset rows for the walker2d and hopper datasets it has, and the worst-case column."""
    import hashlib
    import shutil

    store = tmp_path / "results.sqlite"
    shutil.copy(Path(__file__).resolve().parents[1] / "docs" / "results" / "quick" / "results.sqlite", store)
    before = hashlib.sha256(store.read_bytes()).hexdigest()
    done = run_cli("report", str(store), "--out", str(tmp_path / "quick"), "--reps", "200")
    assert done.returncode == 0, done.stderr
    assert hashlib.sha256(store.read_bytes()).hexdigest() == before  # a report never changes its store
    text = (tmp_path / "quick" / "paper_comparison.md").read_text()
    assert "| TD3+BC | walker2d-expert | critic@0.05 | 67.27 +- 8.77 | [56.38, 78.16] | -36% |" in text
    assert "Table 1 is the IQM over walker2d-expert, walker2d-medium-expert, walker2d-medium-replay" in text
    assert "worst@0.05" in (tmp_path / "quick" / "table1.md").read_text()
    assert "twin sum, clean side trained" in (tmp_path / "quick" / "table1.md").read_text()


def test_the_paper_cpu_readme_states_the_committed_stores_own_counts():
    """docs/results/paper-cpu/README.md's count of finished runs and evaluations is the committed store's
    (`make check-results` checks that the report beside it regenerates from that store)."""
    import re

    folder = Path(__file__).resolve().parents[1] / "docs" / "results" / "paper-cpu"
    stated = re.search(r"\*\*(\d+) of (\d+) runs\*\* done, with \*\*(\d+) evaluations\*\*",
                       (folder / "README.md").read_text())
    assert stated, "the README's status line no longer states the counts"
    store = Store(folder / "results.sqlite", read_only=True)
    counts, evals = store.counts(), len(store.evals())
    store.close()
    done, total = counts["done"], sum(counts.values())
    assert [int(g) for g in stated.groups()] == [done, total, evals]


def test_the_readme_states_the_committed_reports_tally_of_attacked_cells():
    """README's count of the paper-cpu attacked per-dataset cells that differ from the paper's is the one
    paper_comparison.md (regenerated bit for bit from the committed store by `make check-results`) states."""
    import re

    root = Path(__file__).resolve().parents[1]
    report = (root / "docs" / "results" / "paper-cpu" / "paper_comparison.md").read_text()
    tally = re.search(r"Attacked cells with Welch's test: (\d+), of which (\d+) differ \((\d+) orad higher, (\d+) "
                      r"orad lower\)", report)
    stated = re.search(r"of the (\d+) cells, (\d+) differ \((\d+) with orad higher; (\d+) lower",
                       (root / "README.md").read_text())
    assert tally and stated, "the report's tally or the README's statement of it is gone"
    assert stated.groups() == tally.groups()


def _quoted_intervals(text: str) -> list[tuple[str, str, str]]:
    """Every "x [lo, hi]" a text quotes (percentages too: "-1.4% [-12.8%, +11.1%]"), as written."""
    import re

    number = r"[-+]?\d+(?:\.\d+)?"
    return re.findall(rf"({number})%?\s*\[\s*({number})%?,\s*({number})%?\s*\]", text)


def _states(report: list[tuple[str, str, str]], quoted: tuple[str, str, str]) -> bool:
    """Whether some interval of the report, rounded to the quote's decimals, is the quoted one."""
    decimals = [len(x.partition(".")[2]) for x in quoted]
    return any(all(abs(float(r) - float(q)) <= 0.5 * 10 ** -d + 1e-9 for r, q, d in zip(row, quoted, decimals))
               for row in report)


def test_every_interval_the_readmes_results_section_quotes_is_one_the_committed_report_states():
    """README's "Results so far" quotes the paper-cpu report's intervals by hand; after a publish moves them (a
    dataset more in a pooled claim), a quote left behind would be a stale number. Each must be an interval of
    the committed report (its *.md tables, regenerated bit for bit by `make check-results`) at the quote's
    rounding."""
    root = Path(__file__).resolve().parents[1]
    folder = root / "docs" / "results" / "paper-cpu"
    report = [row for f in sorted(folder.glob("*.md")) if f.name != "README.md"
              for row in _quoted_intervals(f.read_text())]
    readme = root.joinpath("README.md").read_text()
    section = readme[readme.index("## Results so far"):readme.index("## Quickstart")]
    quoted = _quoted_intervals(section)
    assert len(quoted) > 20, "the results section no longer quotes the report's intervals"
    assert _states(report, ("-29.3", "-37.2", "-21.4")) and not _states(report, ("-29.3", "-37.2", "-21.5"))
    stale = [" ".join(q) for q in quoted if not _states(report, q)]
    assert not stale, f"README quotes intervals the committed paper-cpu report does not state: {stale}"


def test_the_caption_names_each_q_r_fit_by_key_and_in_words():
    """A robust-critic evaluation's protocol names its Q_R fit by key and, since 2026-12-16, in words; the caption
    of every table says both (the committed paper-cpu store, re-evaluated with the authors' 150k TD steps). A store
    made before is read by key where the key is orad's default fit (the quick store's 20k)."""

    from orad.report_data import collect, protocol_caption

    results = Path(__file__).resolve().parents[1] / "docs" / "results"
    paper_cpu = protocol_caption(collect(results / "paper-cpu" / "results.sqlite").protocol)
    assert "Q_R of the robust critic attack: fit a19334afcd84 (150k TD steps on 10k transitions)." in paper_cpu
    quick = protocol_caption(collect(results / "quick" / "results.sqlite").protocol)
    assert "Q_R of the robust critic attack: fit e8bcd19d929a (20k TD steps on 10k transitions)." in quick


def test_a_cell_with_runs_still_to_finish_is_left_out_whole_and_named(tmp_path):
    """A running sweep: hopper-expert's 3 seeds are done, walker2d-expert has 1 done and 2 pending. The report
    leaves walker2d-expert out (its one seed beside hopper's three would truncate every aggregate to one seed a
    dataset) and names it in every caption; hopper-expert's interval is over all 3 of its seeds."""
    jobs = [TrainJob("td3bc", d, "none", "", 0.0, s, 1000) for d in ("hopper-expert", "walker2d-expert")
            for s in SEEDS]
    store = Store(tmp_path / "running.sqlite")
    store.add_jobs("running", jobs)
    by_key = {j.key: j for j in jobs}
    while (job := store.claim()) is not None:
        if by_key[job.key].dataset == "walker2d-expert" and by_key[job.key].seed > 0:
            continue  # claimed and never finished: still running
        for attack, eps in (("clean", 0.0), ("critic", 0.05)):
            score = _score(by_key[job.key], attack, eps)
            store.record_eval(job.key, attack, eps, 2, score * 30, [score - 1, score + 1], 0.5)
        store.finish(job.key, 1.0, 300.0, "nowhere", None)
    store.close()
    done = run_cli("report", str(tmp_path / "running.sqlite"), "--out", str(tmp_path / "out"), "--reps", "300")
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["datasets"] == ["hopper-expert"]
    assert summary["protocol"]["left_out"] == ["TD3+BC on walker2d-expert (1 of 3 runs done)"]
    clean = summary["table1"]["methods"]["TD3+BC"]["clean"]
    assert clean["runs"] == 3 and clean["iqm"]["low"] < clean["iqm"]["high"]
    for name in ("table1.md", "claims.md", "paper_comparison.md", "per_task.md"):
        assert "Left out until all their runs are done: TD3+BC on walker2d-expert (1 of 3 runs done)." in (
            tmp_path / "out" / name).read_text(), name


def test_table1_leaves_out_a_method_still_filling_instead_of_shrinking_to_its_datasets(tmp_path):
    """A sweep filling IQL: TD3+BC is done on two datasets, IQL on hopper-expert only (walker2d-expert pending).
    Table 1 stays over both datasets with TD3+BC and names IQL as left out; once no run is left to finish, Table 1
    is over the datasets every method has (the finished store's rule, as CQL on one dataset in the fixture)."""
    from orad import report

    datasets = ["hopper-expert", "walker2d-expert"]
    jobs = [TrainJob(a, d, "none", "", 0.0, s, 1000) for a in ("td3bc", "iql") for d in datasets for s in SEEDS]
    store = Store(tmp_path / "filling.sqlite")
    store.add_jobs("filling", jobs)
    by_key = {j.key: j for j in jobs}

    def finish(job):
        for attack, eps in (("clean", 0.0), ("critic", 0.05)):
            score = _score(by_key[job.key], attack, eps)
            store.record_eval(job.key, attack, eps, 2, score * 30, [score - 1, score + 1], 0.5)
        store.finish(job.key, 1.0, 300.0, "nowhere", None)

    waiting = []
    while (job := store.claim()) is not None:
        if (by_key[job.key].algo, by_key[job.key].dataset) == ("iql", "walker2d-expert"):
            waiting.append(job)  # claimed, not finished yet
            continue
        finish(job)
    report.write_report(tmp_path / "filling.sqlite", tmp_path / "out", reps=200)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["table1"]["datasets"] == datasets and list(summary["table1"]["methods"]) == ["TD3+BC"]
    assert summary["table1"]["still_filling"] == ["IQL"]
    assert "Left out of this table while the store still has runs of it to finish" in (
        tmp_path / "out" / "table1.md").read_text()
    assert summary["per_task"]["IQL"].keys() == {"hopper-expert"}  # its finished cell is still reported
    for job in waiting:
        finish(job)
    store.close()
    report.write_report(tmp_path / "filling.sqlite", tmp_path / "done", reps=200)
    summary = json.loads((tmp_path / "done" / "summary.json").read_text())
    assert set(summary["table1"]["methods"]) == {"TD3+BC", "IQL"} and summary["table1"]["still_filling"] == []


def test_unequal_seeds_between_datasets_are_named_in_the_caption(tmp_path):
    """A finished sweep that gave hopper-expert 3 seeds and walker2d-expert 2: both enter the report, each
    dataset's own row keeps all its seeds, an aggregate over both keeps 2 of each (a (seeds, datasets) matrix),
    and the caption says so rather than dropping a seed silently."""
    from orad.report_data import collect, protocol_caption, score_matrix

    jobs = [TrainJob("td3bc", "hopper-expert", "none", "", 0.0, s, 1000) for s in SEEDS]
    jobs += [TrainJob("td3bc", "walker2d-expert", "none", "", 0.0, s, 1000) for s in SEEDS[:2]]
    store = Store(tmp_path / "unequal.sqlite")
    store.add_jobs("unequal", jobs)
    by_key = {j.key: j for j in jobs}
    while (job := store.claim()) is not None:
        score = _score(by_key[job.key], "clean", 0.0)
        store.record_eval(job.key, "clean", 0.0, 2, score * 30, [score - 1, score + 1], 0.5)
        store.finish(job.key, 1.0, 300.0, "nowhere", None)
    store.close()
    data = collect(tmp_path / "unequal.sqlite")
    assert data.protocol["unequal_seeds"] == ["TD3+BC (hopper-expert 3, walker2d-expert 2)"]
    assert "Seeds differ between datasets for TD3+BC (hopper-expert 3, walker2d-expert 2)" in protocol_caption(
        data.protocol)
    cells = data.cells["TD3+BC"]
    assert score_matrix(cells, "clean", ["hopper-expert"]).shape == (3, 1)
    both = score_matrix(cells, "clean", ["hopper-expert", "walker2d-expert"])
    assert both.shape == (2, 2) and both[:, 0].tolist() == [_score(j, "clean", 0.0) for j in jobs[:2]]
    assert "unequal_seeds" not in collect(Path(__file__).resolve().parents[1] / "docs" / "results" / "paper-cpu"
                                          / "results.sqlite").protocol  # a preset's cells all have 3 seeds


def test_a_one_seed_cell_is_compared_with_the_paper_without_a_ci(tmp_path):
    """One seed has no spread: paper_comparison shows its score as one run and places no paper value inside or
    outside a zero-width interval (the direction of the change is still read)."""
    jobs = [TrainJob("td3bc", "walker2d-expert", "none", "", 0.0, 0, 1000)]
    store = Store(tmp_path / "one.sqlite")
    store.add_jobs("one", jobs)
    job = store.claim()
    for attack, eps in (("clean", 0.0), ("critic", 0.05)):
        score = _score(jobs[0], attack, eps)
        store.record_eval(job.key, attack, eps, 2, score * 30, [score - 1, score + 1], 0.5)
    store.finish(job.key, 1.0, 300.0, "nowhere", None)
    store.close()
    done = run_cli("report", str(tmp_path / "one.sqlite"), "--out", str(tmp_path / "out"), "--reps", "100")
    assert done.returncode == 0, done.stderr
    cells = json.loads((tmp_path / "out" / "summary.json").read_text())["paper_comparison"]["per_dataset"]
    critic = next(c for c in cells if c["evaluation"] == "critic@0.05")
    # one run has no spread to test its change from clean: only the paper's change is read
    assert critic["runs"] == 1 and critic["verdict"] == "paper down; one run: no CI"
    assert critic["orad_change_test"] is None and critic["paper_change_test"]["high"] < 0
    text = (tmp_path / "out" / "paper_comparison.md").read_text()
    assert f"{_score(jobs[0], 'critic', 0.05):.2f} (1 run)" in text and "orad's CI" not in text
