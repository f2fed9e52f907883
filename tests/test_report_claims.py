"""claims.md (orad.report_claims): the paper's Section 5 claims checked on a real SQLite store filled with known
scores, whose verdicts are fixed by construction; the paired/unpaired IQM comparison against its definition;
and the verdict rules themselves."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as scipy_stats
from scipy.stats import trim_mean

from orad import paper, report_claims, report_data, stats
from orad.experiments.spec import TrainJob
from orad.experiments.store import Store
from orad.report_claims import _direction, _no_gain, combine
from orad.report_data import NO_CHANGE

NINE = paper.text()["datasets"]
SEEDS = [0, 1, 2]
DROP = {"clean": 0.0, "random": 5.0, "actor": 15.0, "critic": 25.0, "robust_critic": 35.0}


def _score(job: TrainJob, attack: str) -> float:
    """Undefended: each attack lowers the score by a fixed amount, in the paper's order. The actor defense keeps
    half of it (and +3 clean); the critic defense keeps 70% on medium-expert, loses 15 more on the other types
    (no gain there) and is 10 lower clean. A seed's own level, shared by all its scores, spreads more on each
    environment in turn (hopper, halfcheetah, walker2d), so each dataset's seeds have their own variance and a
    test that mixed the datasets' columns would give other intervals."""
    base = 50 + 4 * NINE.index(job.dataset) + (2 + NINE.index(job.dataset) // 3) * job.seed
    drop = DROP[attack]
    if job.defense == "actor":
        return base + 3 if attack == "clean" else base - 0.5 * drop
    if job.defense == "critic":
        if attack == "clean":
            return base - 10
        return base - 0.3 * drop if job.dataset.endswith("-medium-expert") else base - drop - 15
    return base - drop


def _fill(path, jobs, score_of=_score, skip=lambda job, attack: False) -> None:
    """A real store of finished runs scored by `score_of`; `skip(job, attack)`: an evaluation not recorded."""
    store = Store(path)
    store.add_jobs("claims", jobs)
    while (job := store.claim()) is not None:
        for attack in DROP:
            if skip(job, attack):
                continue
            eps = 0.0 if attack == "clean" else 0.05
            score = score_of(job, attack)
            store.record_eval(job.key, attack, eps, 2, score * 30, [score - 1, score + 1], 0.5)
        store.finish(job.key, 10.0, 100.0, "nowhere")
    store.close()


@pytest.fixture(scope="module")
def claims(tmp_path_factory):
    root = tmp_path_factory.mktemp("claims")
    jobs = [TrainJob("td3bc", d, "none", "", 0.0, s, 1000) for d in NINE for s in SEEDS]
    jobs += [TrainJob("td3bc", d, defense, defense, 1.0, s, 1000) for defense in ("actor", "critic") for d in NINE
             for s in SEEDS]
    _fill(root / "results.sqlite", jobs)
    data = report_data.collect(root / "results.sqlite")
    checked = json.loads(json.dumps(report_claims.check(data, 300)))  # as summary.json holds it
    return {c["number"]: c for c in checked["claims"]}, report_claims.render(checked, data), jobs


def test_attack_claims_follow_the_known_drops_and_carry_the_papers_numbers(claims):
    by_number, text, jobs = claims
    one, two = by_number[1], by_number[2]
    assert one["verdict"] == two["verdict"] == "reproduced" and not one["partial"]
    critic = next(r for r in one["rows"] if r["comparison"] == "critic vs clean")
    undefended = [j for j in jobs if j.defense == "none"]
    assert critic["x"] == pytest.approx(trim_mean([_score(j, "critic") for j in undefended], 0.25))
    assert critic["difference"]["value"] == pytest.approx(-25.0)
    # Paired: the same runs under both evaluations, a constant drop: neither CI has width.
    assert critic["difference"]["low"] == pytest.approx(-25.0) and critic["difference"]["high"] == pytest.approx(-25.0)
    seeds = critic["seeds"]
    assert seeds["difference"] == pytest.approx({"value": -25.0, "low": -25.0, "high": -25.0})
    # The level over seeds: the mean over datasets of the seeds' mean there (all datasets have 3 seeds: the mean).
    assert seeds["x"] == pytest.approx(np.mean([_score(j, "critic") for j in undefended]))
    rel = seeds["relative"]  # printed to a tenth of a percent, so the +2% of the 'no gain' rule can be checked
    assert f"| {100 * rel['value']:+.1f}% [{100 * rel['low']:+.1f}%, {100 * rel['high']:+.1f}%] |" in text
    assert critic["paper_change"] == pytest.approx(37 / 87 - 1)
    assert (critic["datasets"], critic["of"], critic["runs"]) == (9, 9, [3, 3])
    assert [r["comparison"] for r in two["rows"]] == ["robust_critic vs critic", "critic vs actor", "actor vs random"]
    assert "## Claim 2: attack strength: robust critic > critic > actor > random -- **reproduced**" in text


def test_a_defense_row_over_seeds_is_welchs_test_per_dataset_combined(claims):
    """The actor defense under attack on one dataset type: per dataset, each seed's mean over the four attacks;
    on one dataset the interval is scipy's Welch interval of those means, over three the Satterthwaite sum."""
    by_number, _, jobs = claims
    attacks = paper.PAPER_ATTACKS

    def seed_means(defense, dataset):
        return np.array([np.mean([_score(j, a) for a in attacks]) for j in jobs
                         if j.defense == defense and j.dataset == dataset])

    expert = next(r for r in by_number[4]["rows"] if "on expert" in r["comparison"])
    groups = [(seed_means("actor", d), seed_means("none", d)) for d in NINE if report_data.dataset_type(d) == "expert"]
    # By hand: the mean of the datasets' differences; the variances of the six seed means summed over 3^2;
    # Welch-Satterthwaite's degrees of freedom (2 for each side's 3 seeds).
    pieces = [np.var(side, ddof=1) / 3 / 9 for pair in groups for side in pair]
    freedom = sum(pieces) ** 2 / sum(p ** 2 / 2 for p in pieces)
    half = scipy_stats.t.ppf(0.975, freedom) * np.sqrt(sum(pieces))
    centre = np.mean([x.mean() - y.mean() for x, y in groups])
    assert expert["seeds"]["difference"] == pytest.approx(
        {"value": centre, "low": centre - half, "high": centre + half})
    assert expert["seeds"]["freedom"] == pytest.approx(freedom)
    # On one dataset it is Welch's test itself.
    welch = scipy_stats.ttest_ind(*groups[0], equal_var=False).confidence_interval(0.95)
    single = stats.compare_over_seeds(groups[:1], paired=False).difference
    assert [single.low, single.high] == pytest.approx(list(welch))


def test_defense_claims_give_the_verdicts_built_into_the_scores(claims):
    by_number, text, _ = claims
    three = {r["comparison"]: r for r in by_number[3]["rows"]}
    assert three["actor defense vs TD3+BC, under attack"]["verdict"] == "reproduced"
    assert three["actor defense vs TD3+BC, under attack"]["paper_change"] == 0.11  # the paper's stated +11%
    assert by_number[4]["verdict"] == "reproduced" and len(by_number[4]["rows"]) == 3
    five = {r["comparison"]: r for r in by_number[5]["rows"]}
    assert five["critic defense vs TD3+BC on medium-expert, under attack"]["verdict"] == "reproduced"
    assert five["critic defense vs TD3+BC on expert, under attack"]["verdict"] == "reproduced"  # no gain
    assert five["critic defense vs TD3+BC on expert, under attack"]["seeds"]["relative"]["high"] < NO_CHANGE
    six = {r["comparison"]: r for r in by_number[6]["rows"]}
    assert six["actor defense vs TD3+BC, clean"]["verdict"] == "reproduced"
    assert six["critic defense vs TD3+BC, clean"]["verdict"] == "not reproduced"  # 10 lower by construction
    assert by_number[6]["verdict"] == "not reproduced"
    # Whatever the pooled numbers give, each verdict is the documented rule applied to the CI over seeds shown.
    for claim in by_number.values():
        for row in claim["rows"]:
            d, rel = row["seeds"]["difference"], row["seeds"]["relative"]
            if row["expects"] == "no gain":
                expected = ("not reproduced" if d["low"] > 0 else "reproduced" if rel["high"] < NO_CHANGE
                            else "inconclusive")
            else:
                sign = 1 if row["expects"] == "higher" else -1
                low, high = sorted((sign * d["low"], sign * d["high"]))
                expected = "reproduced" if low > 0 else "not reproduced" if high < 0 else "inconclusive"
            assert row["verdict"] == expected, row
        assert claim["verdict"] == combine([r["verdict"] for r in claim["rows"]])
    assert "+7.5% (57/53)" in text  # the paper's stated IQMs do not give its stated +11%


def _appendix(defense: str, dataset: str) -> dict:
    return next(r.values for r in paper.appendix_rows() if r.defense == defense and r.datasets == (dataset,))


def test_the_papers_same_datasets_change_is_its_appendix_over_the_rows_own_datasets(claims):
    by_number, text, _ = claims
    critic = next(r for r in by_number[1]["rows"] if r["comparison"] == "critic vs clean")
    undefended = [_appendix("none", d) for d in NINE]
    assert critic["paper_same_datasets"] == pytest.approx(
        sum(v["critic"] for v in undefended) / sum(v["clean"] for v in undefended) - 1)
    # A per-type row: only that type's three datasets, the four attacks pooled on each side.
    expert = next(r for r in by_number[4]["rows"] if "on expert" in r["comparison"])
    level = lambda defense: sum(_appendix(defense, d)[a] for d in NINE if d.endswith("-expert")  # noqa: E731
                                and not d.endswith("medium-expert") for a in paper.PAPER_ATTACKS)
    assert expert["paper_same_datasets"] == pytest.approx(level("actor") / level("none") - 1)
    assert expert["paper_change"] is None  # the text states no per-type number
    rel = expert["seeds"]["relative"]  # a ratio of means against a ratio of means
    assert expert["paper_same_inside"] == (rel["low"] <= expert["paper_same_datasets"] <= rel["high"])
    critic_iqm = critic["relative"]  # the text's IQM ratio against orad's IQM ratio
    assert critic["paper_inside"] == (critic_iqm["low"] <= critic["paper_change"] <= critic_iqm["high"])
    assert "| paper, text (9 datasets) | inside the IQM CI | paper, same datasets | inside the seeds' CI |" in text


def test_a_partial_store_is_compared_with_the_paper_on_its_own_datasets(tmp_path):
    jobs = [TrainJob("td3bc", "hopper-medium-expert", defense, defense if defense != "none" else "", float(defense != "none"),
                     s, 1000) for defense in ("none", "actor") for s in SEEDS]
    _fill(tmp_path / "results.sqlite", jobs)
    checked = report_claims.check(report_data.collect(tmp_path / "results.sqlite"), 200)
    rows = {r["comparison"]: r for c in checked["claims"] for r in c["rows"]}
    none, actor = _appendix("none", "hopper-medium-expert"), _appendix("actor", "hopper-medium-expert")
    assert rows["random vs clean"]["paper_same_datasets"] == pytest.approx(none["random"] / none["clean"] - 1)
    under = rows["actor defense vs TD3+BC, under attack"]
    assert under["paper_same_datasets"] == pytest.approx(
        sum(actor[a] for a in paper.PAPER_ATTACKS) / sum(none[a] for a in paper.PAPER_ATTACKS) - 1)
    assert under["paper_change"] == 0.11  # the nine-dataset text figure is still shown beside it
    assert rows["actor defense vs TD3+BC, clean"]["paper_same_datasets"] == pytest.approx(
        actor["clean"] / none["clean"] - 1)


def test_one_run_per_dataset_gives_no_verdict(tmp_path):
    jobs = [TrainJob("td3bc", "hopper-expert", "none", "", 0.0, 0, 1000),
            TrainJob("td3bc", "hopper-expert", "actor", "actor", 1.0, 0, 1000)]
    _fill(tmp_path / "results.sqlite", jobs)
    checked = report_claims.check(report_data.collect(tmp_path / "results.sqlite"), 200)
    rows = [r for c in checked["claims"] for r in c["rows"]]
    assert rows and all(r["verdict"] == "inconclusive" for r in rows)  # even the 25-point attack drop
    assert all(c["partial"] for c in checked["claims"])
    assert any("claim 5" in line for line in checked["not_checked"])  # no critic defense in this store


def test_the_verdict_is_the_test_over_seeds_not_the_iqm_bootstrap(tmp_path):
    """The actor defense +4 under every attack on hopper's datasets, each seed 8 points from the next on all its
    scores: the bootstrap resamples each task's runs on their own, as if the seeds' levels were not shared across
    tasks, and its CI clears 0; over seeds (the independent units) the CI holds 0, and so the verdict is
    inconclusive."""
    def score_of(job, attack):
        return 50 + 4 * NINE.index(job.dataset) + 8 * job.seed - DROP[attack] + 4 * (job.defense == "actor")

    hopper = [d for d in NINE if d.startswith("hopper")]
    jobs = [TrainJob("td3bc", d, defense, defense if defense != "none" else "", float(defense != "none"), s, 1000)
            for defense in ("none", "actor") for d in hopper for s in SEEDS]
    _fill(tmp_path / "results.sqlite", jobs, score_of)
    checked = report_claims.check(report_data.collect(tmp_path / "results.sqlite"), 500)
    row = next(r for c in checked["claims"] for r in c["rows"]
               if r["comparison"] == "actor defense vs TD3+BC, under attack")
    assert row["difference"]["value"] == pytest.approx(4.0) and row["difference"]["low"] > 0  # the bootstrap: "shown"
    seeds = row["seeds"]["difference"]
    assert seeds["value"] == pytest.approx(4.0) and seeds["low"] < 0 < seeds["high"]
    assert row["verdict"] == "inconclusive"


def test_a_run_missing_an_evaluation_is_left_out_not_paired_with_another(tmp_path):
    """Seed 1 of hopper-expert has no critic-attack evaluation: the paired rows compare seeds 0 and 2 with
    themselves (a constant drop of 25: no width), where pairing by position would set seed 1's clean score
    against seed 2's attacked one."""
    jobs = [TrainJob("td3bc", "hopper-expert", "none", "", 0.0, s, 1000) for s in SEEDS]
    _fill(tmp_path / "results.sqlite", jobs, skip=lambda job, attack: job.seed == 1 and attack == "critic")
    data = report_data.collect(tmp_path / "results.sqlite")
    cells = data.cells[report_claims._td3bc_methods(data)["none"]]
    both = report_data.pooled_matrix(cells, ["clean", "critic@0.05"], ["hopper-expert"])
    by_seed = {j.seed: j for j in jobs}
    assert both.tolist() == [[_score(by_seed[s], "clean"), _score(by_seed[s], "critic")] for s in (0, 2)]
    rows = {r["comparison"]: r for c in report_claims.check(data, 200)["claims"] for r in c["rows"]}
    assert rows["critic vs clean"]["runs"] == [2, 2]
    assert rows["critic vs clean"]["seeds"]["difference"] == pytest.approx(
        {"value": -25.0, "low": -25.0, "high": -25.0})
    assert rows["random vs clean"]["runs"] == [3, 3]  # the other evaluations keep all three runs


def test_compare_iqm_against_its_definition():
    rng = np.random.default_rng(0)
    y = rng.normal(50, 5, (5, 4))
    paired = stats.compare_iqm(0.8 * y, y, paired=True, reps=500)
    assert paired.relative.value == pytest.approx(-0.2)
    assert paired.relative.low == pytest.approx(-0.2) and paired.relative.high == pytest.approx(-0.2)
    x = rng.normal(60, 5, (3, 4))
    unpaired = stats.compare_iqm(x, y, paired=False, reps=500)
    assert unpaired.x == pytest.approx(trim_mean(x.ravel(), 0.25))
    assert unpaired.difference.value == pytest.approx(trim_mean(x.ravel(), 0.25) - trim_mean(y.ravel(), 0.25))
    assert unpaired.difference.low < unpaired.difference.value < unpaired.difference.high
    assert stats.compare_iqm(x, y, paired=False, reps=500) == unpaired  # seeded: the same intervals
    assert stats.compare_iqm(y - 100, y, paired=True, reps=200).relative is not None
    assert stats.compare_iqm(y, y - 100, paired=True, reps=200).relative is None  # IQM(y) <= 0: no ratio
    with pytest.raises(Exception, match="same runs"):
        stats.compare_iqm(x, y, paired=True)


def test_verdict_rules():
    e = stats.Estimate
    assert _direction(e(-3, -5, -1), "lower") == "reproduced"
    assert _direction(e(3, 1, 5), "lower") == "not reproduced"
    assert _direction(e(-1, -4, 2), "lower") == "inconclusive"
    assert _direction(e(3, 1, 5), "higher") == "reproduced"
    gain = stats.SeedComparison(55, 50, e(5, 1, 9), e(0.1, 0.02, 0.18), 4.0)
    flat = stats.SeedComparison(50, 50, e(0, -3, 0.5), e(0.0, -0.06, 0.01), 4.0)
    unclear = stats.SeedComparison(51, 50, e(1, -3, 5), e(0.02, -0.06, 0.1), 4.0)
    assert (_no_gain(gain), _no_gain(flat), _no_gain(unclear)) == ("not reproduced", "reproduced", "inconclusive")
    assert combine(["reproduced", "reproduced"]) == "reproduced"
    assert combine(["reproduced", "inconclusive"]) == "inconclusive"
    assert combine(["inconclusive", "not reproduced"]) == "not reproduced"
