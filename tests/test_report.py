"""experiments.stats on numbers worked by hand, and experiments.report on tiny runs: every value of the table
recomputed from metrics.jsonl, seeds merged across directories, and every refused merge named."""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest

from experiments import report, stats

# ---- statistics on fixed numbers ------------------------------------------------------------------------------


def t_quantile_df2(p: float) -> float:
    """The Student-t quantile with 2 degrees of freedom, in closed form."""
    return (2 * p - 1) * math.sqrt(2 / (4 * p * (1 - p)))


def t_sf_df2(t: float) -> float:
    """P(T > t) for 2 degrees of freedom, in closed form: F(t) = 1/2 + t / (2 sqrt(2 + t^2))."""
    return 0.5 - t / (2 * math.sqrt(2 + t * t))


def t_sf_df1(t: float) -> float:
    """P(T > t) for 1 degree of freedom (Cauchy): F(t) = 1/2 + atan(t) / pi."""
    return 0.5 - math.atan(t) / math.pi


def test_final_performance_is_the_mean_of_the_last_ten_evaluations():
    assert stats.final_performance(list(range(1, 13))) == pytest.approx(7.5)  # mean of 3..12
    assert stats.final_performance([4.0, 6.0]) == 5.0  # fewer than 10: all of them


def test_mean_ci_is_the_student_t_interval():
    # [1, 2, 4]: mean 7/3, sample variance ((4/3)^2 + (1/3)^2 + (5/3)^2) / 2 = 7/3.
    iv = stats.mean_ci([1.0, 2.0, 4.0])
    half = t_quantile_df2(0.975) * math.sqrt(7 / 3) / math.sqrt(3)
    assert t_quantile_df2(0.975) == pytest.approx(4.302653, abs=1e-6)  # the printed t-table value
    assert (iv.estimate, iv.n) == (pytest.approx(7 / 3), 3)
    assert (iv.low, iv.high) == (pytest.approx(7 / 3 - half), pytest.approx(7 / 3 + half))
    # Two seeds: one degree of freedom, t = tan(0.475 pi) = 12.706.
    iv = stats.mean_ci([1.0, 3.0])
    half = math.tan(math.pi * 0.475) * math.sqrt(2) / math.sqrt(2)
    assert (iv.low, iv.high) == (pytest.approx(2 - half), pytest.approx(2 + half))


def test_one_seed_has_no_interval_and_says_so():
    for iv in (stats.mean_ci([3.0]), stats.iqm_ci([3.0])):
        assert (iv.estimate, iv.low, iv.high, iv.n) == (3.0, None, None, 1)
        assert iv.note == "1 seed: no confidence interval"
    t = stats.compare({0: 1.0}, {0: 0.0})
    assert (t.kind, t.p, t.effect, t.difference) == ("paired", None, None, 1.0) and "2 seeds" in t.note


def test_paired_t_test_by_hand():
    # d = a - b = [2, 1, 4]: mean 7/3, SD sqrt(7/3), t = (7/3) / (sqrt(7/3) / sqrt(3)) = sqrt(7), 2 d.o.f.
    t = stats.paired_test([3.0, 5.0, 10.0], [1.0, 4.0, 6.0])
    assert (t.kind, t.n_a, t.effect_name) == ("paired", 3, "d_z")
    assert t.statistic == pytest.approx(math.sqrt(7))
    assert t.p == pytest.approx(t_sf_df2(math.sqrt(7)))
    assert t.p == pytest.approx(0.059041, abs=1e-6)
    assert t.effect == pytest.approx((7 / 3) / math.sqrt(7 / 3))  # Cohen's d_z
    # One-sided: the same data the other way round is far from significant.
    assert stats.paired_test([1.0, 4.0, 6.0], [3.0, 5.0, 10.0]).p == pytest.approx(1 - t.p)
    # n = 2: d = [1, 2], t = 1.5 / (sqrt(0.5) / sqrt(2)) = 3, 1 d.o.f.
    t2 = stats.paired_test([2.0, 5.0], [1.0, 3.0])
    assert t2.p == pytest.approx(t_sf_df1(3.0))


def test_welch_test_by_hand():
    from scipy.stats import t as student_t

    a, b = [1.0, 2.0, 4.0], [0.0, 1.0]  # means 7/3 and 1/2, variances 7/3 and 1/2
    se2a, se2b = (7 / 3) / 3, 0.5 / 2
    tstat = (7 / 3 - 1 / 2) / math.sqrt(se2a + se2b)
    dof = (se2a + se2b) ** 2 / (se2a ** 2 / 2 + se2b ** 2 / 1)  # Welch-Satterthwaite
    res = stats.welch_test(a, b)
    assert (res.kind, res.n_a, res.n_b, res.effect_name) == ("welch", 3, 2, "d_av")
    assert res.statistic == pytest.approx(tstat)
    assert res.p == pytest.approx(student_t.sf(tstat, dof))
    assert res.effect == pytest.approx((7 / 3 - 1 / 2) / math.sqrt((7 / 3 + 1 / 2) / 2))
    # compare() pairs only identical seed sets.
    assert stats.compare({0: 1.0, 1: 2.0, 2: 4.0}, {5: 0.0, 6: 1.0}).p == pytest.approx(res.p)


def test_a_test_without_variance_says_so():
    t = stats.paired_test([2.0, 3.0], [1.0, 2.0])  # differences all 1
    assert t.p is None and "all equal" in t.note


def test_iqm_and_its_bootstrap_interval_are_deterministic_and_leave_numpy_alone():
    values = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 100.0]
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    iv = stats.iqm_ci(values, reps=500)
    assert np.array_equal(np.random.get_state()[1], before)  # the caller's global RNG is put back
    assert iv.estimate == pytest.approx(np.mean([3.0, 4.0, 5.0, 6.0]))  # the middle half of eight values
    assert 1.0 <= iv.low <= iv.estimate <= iv.high <= 100.0
    assert stats.iqm_ci(values, reps=500) == iv
    # Two values: a resample is (a, a), (a, b) or (b, b), a quarter of them each way, so the 2.5% and 97.5%
    # percentiles are the two values themselves.
    two = stats.iqm_ci([1.0, 3.0], reps=500)
    assert (two.estimate, two.low, two.high) == (2.0, 1.0, 3.0)


# ---- report on tiny runs ----------------------------------------------------------------------------------------

EPOCHS = 12  # more than the 10 evaluations that final performance averages


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """GLOBEX and PEARL on the point robot, seeds 0 and 1 each, tiny preset: {algo: run directory}."""
    from experiments.train import main as train

    root = tmp_path_factory.mktemp("runs")
    dirs = {}
    for algo in ("globex", "pearl"):
        dirs[algo] = str(root / algo)
        code = train(["--env", "point-robot", "--algo", algo, "--preset", "tiny", "--seeds", "0,1", "--epochs",
                      str(EPOCHS), "--set", "grad_steps_per_epoch=2", "--out", dirs[algo], "--quiet"])
        assert code == 0
    return dirs


def rows_of(run_dir: str) -> list[dict]:
    return [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]


def copy_run(src: str, dst: str, seeds=None, relabel=None, config=None, git=None, row_extra=None) -> str:
    """A copy of a run directory's config.json and metrics.jsonl, edited: keep only `seeds`, rename seeds by
    `relabel`, change config fields, add a git record, add fields to every metrics row (row_extra(row))."""
    os.makedirs(dst)
    record = json.load(open(os.path.join(src, "config.json")))
    rows = rows_of(src)
    if seeds is not None:
        record["runs"] = [r for r in record["runs"] if r["seed"] in seeds]
        rows = [r for r in rows if r["seed"] in seeds]
    if relabel is not None:
        for r in record["runs"] + rows:
            r["seed"] = relabel[r["seed"]]
    record["seeds"] = sorted({r["seed"] for r in record["runs"]})
    record["config"].update(config or {})
    if git is not None:
        record["git"] = git
    for r in rows:
        r.update(row_extra(r) if row_extra else {})
    json.dump(record, open(os.path.join(dst, "config.json"), "w"))
    with open(os.path.join(dst, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
    return dst


def run_report(dirs, out, *extra) -> int:
    return report.main([*map(str, dirs), "--out", str(out), "--bootstrap-reps", "200", *extra])


def read_csv(path) -> list[dict]:
    return list(csv.DictReader(open(path)))


def final_by_seed(run_dir: str, key: str = "adapt_return") -> dict[int, float]:
    """Recomputed from metrics.jsonl: each seed's mean over its last 10 evaluations."""
    rows = rows_of(run_dir)
    out = {}
    for seed in sorted({r["seed"] for r in rows}):
        mine = sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["epoch"])
        out[seed] = sum(r[key] for r in mine[-10:]) / len(mine[-10:])
    return out


def test_every_table_value_is_recomputed_from_the_metrics(tiny_runs, tmp_path, capsys):
    out = tmp_path / "report"
    assert run_report([tiny_runs["globex"], tiny_runs["pearl"]], out) == 0
    table = {r["algo"]: r for r in read_csv(out / "table.csv")}
    assert set(table) == {"globex", "pearl"}
    md = open(out / "table.md").read()
    t1 = math.tan(math.pi * 0.475)  # the 97.5% t quantile at 1 degree of freedom (2 seeds)
    finals = {}
    for algo, run_dir in tiny_runs.items():
        row, rows = table[algo], rows_of(run_dir)
        finals[algo] = f = final_by_seed(run_dir)
        assert len(rows) == 2 * EPOCHS
        assert (row["env"], row["preset"], row["seeds"], row["n_seeds"]) == ("point-robot", "tiny", "0 1", "2")
        assert int(row["epochs"]) == int(row["planned_epochs"]) == EPOCHS
        assert int(row["env_steps"]) == max(r["env_steps"] for r in rows)
        a, b = f[0], f[1]
        mean, half = (a + b) / 2, t1 * abs(a - b) / math.sqrt(2) / math.sqrt(2)
        assert float(row["adapt_return_mean"]) == pytest.approx(mean, rel=1e-12)
        assert float(row["adapt_return_ci_low"]) == pytest.approx(mean - half, rel=1e-12)
        assert float(row["adapt_return_ci_high"]) == pytest.approx(mean + half, rel=1e-12)
        # The IQM of two values is their mean; its bootstrap interval spans the two (see the stats test).
        assert float(row["adapt_return_iqm"]) == pytest.approx(mean, rel=1e-12)
        assert float(row["adapt_return_iqm_low"]) == pytest.approx(min(a, b), rel=1e-12)
        assert float(row["adapt_return_iqm_high"]) == pytest.approx(max(a, b), rel=1e-12)
        assert (f"| {algo} | 2 (0 1) | {EPOCHS} | {row['env_steps']} | {mean:.2f} ± {half:.2f} | "
                f"{mean:.2f} [{min(a, b):.2f}, {max(a, b):.2f}] |") in md
    g, p = finals["globex"], finals["pearl"]
    d = [g[0] - p[0], g[1] - p[1]]
    mean_d, sd_d = (d[0] + d[1]) / 2, abs(d[0] - d[1]) / math.sqrt(2)
    tstat = mean_d / (sd_d / math.sqrt(2))
    row = table["globex"]
    assert (row["baseline"], row["test"], row["effect_size"]) == ("pearl", "paired", "d_z")
    assert float(row["adapt_return_difference"]) == pytest.approx(mean_d, rel=1e-12)
    assert float(row["adapt_return_statistic"]) == pytest.approx(tstat, rel=1e-9)
    assert float(row["adapt_return_p"]) == pytest.approx(t_sf_df1(tstat), rel=1e-9)
    assert float(row["adapt_return_effect"]) == pytest.approx(mean_d / sd_d, rel=1e-9)
    assert table["pearl"]["test"] == table["pearl"]["adapt_return_p"] == ""
    assert (f"| globex | pearl | adapt_return | paired, 2 seeds | {mean_d:+.2f} | {t_sf_df1(tstat):.3g} | "
            f"d_z = {mean_d / sd_d:.2f} |") in md
    # Packages, machine and commit beside the table; a commit that is unknown (no git record: runs made outside a
    # git checkout) is said to be.
    record = json.load(open(os.path.join(tiny_runs["globex"], "config.json")))
    assert f"jax {record['versions']['jax']}" in md and "| cpu |" in md
    if record.get("git") is None or record["git"].get("commit") is None:
        assert "commit unknown for" in md
    else:
        assert f"| {record['git']['commit'][:12]}{' (dirty)' if record['git']['dirty'] else ''} |" in md
    for name in ("fig5_curves.png", "fig5_curves.pdf"):
        assert os.path.getsize(out / name) > 1000, name
    assert open(out / "fig5_curves.png", "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert open(out / "fig5_curves.pdf", "rb").read(5) == b"%PDF-"
    assert capsys.readouterr().out.startswith(f"wrote {out}/table.md")


def test_fig5_curve_is_the_mean_over_seeds_with_a_t_band(tiny_runs):
    from experiments.figures import curve
    from experiments.rundirs import group_runs, load_run_dir

    (group,) = group_runs(load_run_dir(tiny_runs["pearl"]))
    x, mean, low, high = curve(group)
    rows = rows_of(tiny_runs["pearl"])
    for i, epoch in enumerate(range(1, EPOCHS + 1)):
        a, b = (next(r for r in rows if r["seed"] == s and r["epoch"] == epoch) for s in (0, 1))
        half = math.tan(math.pi * 0.475) * abs(a["adapt_return"] - b["adapt_return"]) / 2
        assert x[i] == a["env_steps"] == b["env_steps"]
        assert mean[i] == pytest.approx((a["adapt_return"] + b["adapt_return"]) / 2)
        assert (low[i], high[i]) == (pytest.approx(mean[i] - half), pytest.approx(mean[i] + half))


def test_seeds_merged_from_two_directories_equal_one_run_with_both(tiny_runs, tmp_path):
    whole, pearl = tiny_runs["globex"], tiny_runs["pearl"]
    part0 = copy_run(whole, str(tmp_path / "globex-seeds-0"), seeds={0})
    part1 = copy_run(whole, str(tmp_path / "globex-seeds-1"), seeds={1})
    assert run_report([whole, pearl], tmp_path / "one") == 0
    assert run_report([part0, part1, pearl], tmp_path / "two") == 0
    assert open(tmp_path / "one" / "table.csv").read() == open(tmp_path / "two" / "table.csv").read()
    md = open(tmp_path / "two" / "table.md").read()
    assert f"{part0}<br>{part1}" in md  # both directories listed as the group's provenance


def test_a_merge_of_different_configs_is_refused_naming_the_field(tiny_runs, tmp_path, capsys):
    whole = tiny_runs["globex"]
    part0 = copy_run(whole, str(tmp_path / "a"), seeds={0})
    other = copy_run(whole, str(tmp_path / "b"), seeds={1}, config={"grad_steps_per_epoch": 3})
    assert run_report([part0, other], tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: grad_steps_per_epoch: ")
    assert "--vary grad_steps_per_epoch" in err
    # Named with --vary, they are two groups, labelled by that field.
    assert run_report([part0, other], tmp_path / "out", "--vary", "grad_steps_per_epoch") == 0
    assert [r["group"] for r in read_csv(tmp_path / "out" / "table.csv")] == [
        "globex, grad_steps_per_epoch=2", "globex, grad_steps_per_epoch=3"]
    # checkpoint_every changes what is saved, not what is learned: those runs still merge.
    third = copy_run(whole, str(tmp_path / "c"), seeds={1}, config={"checkpoint_every": 7})
    assert run_report([part0, third], tmp_path / "out2") == 0
    # A config.json from before a field was added (rundirs.ADDED_FIELDS) reads as the value its code ran.
    old = copy_run(whole, str(tmp_path / "d"), seeds={1})
    record = json.load(open(os.path.join(old, "config.json")))
    assert record["config"].pop("newton_loop") == "while"
    json.dump(record, open(os.path.join(old, "config.json"), "w"))
    assert run_report([part0, old], tmp_path / "out3") == 0
    fixed = copy_run(whole, str(tmp_path / "e"), seeds={1}, config={"newton_loop": "fixed"})
    assert run_report([part0, fixed], tmp_path / "out4") == 2
    assert capsys.readouterr().err.startswith("error: newton_loop: ")


def test_different_commits_are_refused_unless_allowed(tiny_runs, tmp_path, capsys):
    whole = tiny_runs["globex"]
    a = copy_run(whole, str(tmp_path / "a"), seeds={0}, git={"commit": "a" * 40, "dirty": False})
    b = copy_run(whole, str(tmp_path / "b"), seeds={1}, git={"commit": "b" * 40, "dirty": True})
    assert run_report([a, b], tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: git: ") and "--allow-commit-mismatch" in err and len(err.splitlines()) == 1
    assert run_report([a, b], tmp_path / "out", "--allow-commit-mismatch") == 0
    md = open(tmp_path / "out" / "table.md").read()
    assert f"| {'a' * 12}<br>{'b' * 12} (dirty) |" in md and "commit unknown" not in md


@pytest.mark.parametrize("case, message", [
    ("missing", "run directory: "),
    ("no-metrics", "metrics: "),
    ("no-config", "config: "),
    ("duplicate", "seeds: seed 0 of globex on point-robot (tiny preset) appears twice"),
    ("epochs", "epochs: runs of globex on point-robot"),
    ("damaged", "config: "),
    ("out-is-a-file", "out: cannot make the directory"),
])
def test_bad_input_is_one_line_and_exit_2(tiny_runs, tmp_path, capsys, case, message):
    whole = tiny_runs["globex"]
    if case == "missing":
        dirs = [tmp_path / "nowhere"]
    elif case == "no-metrics":
        d = copy_run(whole, str(tmp_path / "d"))
        os.remove(os.path.join(d, "metrics.jsonl"))
        dirs = [d]
    elif case == "no-config":
        d = copy_run(whole, str(tmp_path / "d"))
        os.remove(os.path.join(d, "config.json"))
        dirs = [d]
    elif case == "duplicate":
        dirs = [whole, copy_run(whole, str(tmp_path / "d"), seeds={0})]
    elif case == "epochs":
        short = copy_run(whole, str(tmp_path / "d"), seeds={1})
        rows = [r for r in rows_of(short) if r["epoch"] <= EPOCHS - 1]
        open(os.path.join(short, "metrics.jsonl"), "w").writelines(json.dumps(r) + "\n" for r in rows)
        dirs = [copy_run(whole, str(tmp_path / "e"), seeds={0}), short]
    elif case == "out-is-a-file":
        (tmp_path / "out").write_text("")
        dirs = [whole]
    else:
        d = copy_run(whole, str(tmp_path / "d"))
        record = json.load(open(os.path.join(d, "config.json")))
        del record["runs"][0]["seed"]
        json.dump(record, open(os.path.join(d, "config.json"), "w"))
        dirs = [d]
    assert run_report(dirs, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {message}"), err


def test_seeds_that_do_not_pair_get_welch_and_one_seed_no_interval(tiny_runs, tmp_path):
    globex = tiny_runs["globex"]
    pearl = copy_run(tiny_runs["pearl"], str(tmp_path / "p"), relabel={0: 2, 1: 3})
    assert run_report([globex, pearl], tmp_path / "out") == 0
    row = next(r for r in read_csv(tmp_path / "out" / "table.csv") if r["algo"] == "globex")
    g, p = list(final_by_seed(globex).values()), list(final_by_seed(pearl).values())
    assert (row["test"], row["effect_size"]) == ("welch", "d_av")
    assert float(row["adapt_return_p"]) == pytest.approx(stats.welch_test(g, p).p, rel=1e-12)
    assert "Welch, 2 vs 2 seeds" in open(tmp_path / "out" / "table.md").read()
    # One seed a side: the table says there is no interval and no test, and still gets written.
    one = copy_run(globex, str(tmp_path / "g0"), seeds={0})
    pearl0 = copy_run(tiny_runs["pearl"], str(tmp_path / "p0"), seeds={0})
    assert run_report([one, pearl0], tmp_path / "one") == 0
    md = open(tmp_path / "one" / "table.md").read()
    assert "(1 seed: no confidence interval)" in md and "n/a (a paired test needs 2 seeds)" in md


def test_optional_columns_chain_success_and_ood(tiny_runs, tmp_path):
    """adapt_return_chain and success_rate in the metrics rows, and an ood.json beside them, add columns."""
    def extra(row):
        return {"adapt_return_chain": row["adapt_return"] - 1.0, "success_rate": (row["epoch"] % 3) / 3}

    g = copy_run(tiny_runs["globex"], str(tmp_path / "g"), row_extra=extra)
    json.dump({"runs": [{"seed": 0, "adapt_return": -30.0}, {"seed": 1, "adapt_return": -20.0}]},
              open(os.path.join(g, "ood.json"), "w"))
    p = copy_run(tiny_runs["pearl"], str(tmp_path / "p"), row_extra=extra)
    json.dump({"runs": [{"seed": 0, "adapt_return": -31.0}, {"seed": 1, "adapt_return": -22.0}]},
              open(os.path.join(p, "ood.json"), "w"))
    assert run_report([g, p], tmp_path / "out") == 0
    row = next(r for r in read_csv(tmp_path / "out" / "table.csv") if r["algo"] == "globex")
    chain = final_by_seed(g, "adapt_return_chain")
    success = final_by_seed(g, "success_rate")
    assert float(row["adapt_return_chain_mean"]) == pytest.approx((chain[0] + chain[1]) / 2, rel=1e-12)
    assert float(row["success_rate_mean"]) == pytest.approx((success[0] + success[1]) / 2, rel=1e-12)
    assert float(row["ood_adapt_return_mean"]) == -25.0
    # OOD differences 1 and 2: t = 1.5 / (sqrt(0.5) / sqrt(2)) = 3.
    assert float(row["ood_adapt_return_p"]) == pytest.approx(t_sf_df1(3.0), rel=1e-9)
    md = open(tmp_path / "out" / "table.md").read()
    assert "OOD adapt_return: mean ± 95% CI" in md and "adapt_return (chain): IQM [95% CI]" in md
    # An ood.json that covers only some runs of a group: no column, and a note that says why.
    os.remove(os.path.join(p, "ood.json"))
    json.dump({"runs": [{"seed": 0, "adapt_return": -31.0}]}, open(os.path.join(p, "ood.json"), "w"))
    assert run_report([g, p], tmp_path / "out2") == 0
    row = next(r for r in read_csv(tmp_path / "out2" / "table.csv") if r["algo"] == "pearl")
    assert row["ood_adapt_return_mean"] == ""
    assert "no ood_adapt_return column, since" in open(tmp_path / "out2" / "table.md").read()


def test_success_rate_band_is_clipped_to_its_range(tiny_runs, tmp_path):
    """A rate's Student-t band is cut at 0 and 1, its mean unchanged; adapt_return's band is not cut."""
    from experiments.figures import curve
    from experiments.rundirs import group_runs, load_run_dir

    rates = {0: 0.0, 1: 0.3}  # by seed: the 2-seed band is 0.15 +- 1.9, past both ends
    run = copy_run(tiny_runs["pearl"], str(tmp_path / "p"),
                   row_extra=lambda row: {"success_rate": rates[row["seed"]]})
    (group,) = group_runs(load_run_dir(run))
    _, mean, low, high = curve(group, "success_rate")
    assert np.all(mean == pytest.approx(0.15)) and np.all(low == 0.0) and np.all(high == 1.0)
    _, mean_r, low_r, high_r = curve(group)  # adapt_return: not clipped
    assert np.all(low_r < mean_r) and np.all(high_r > mean_r) and np.any(low_r < 0.0)


def test_ablation_variants_are_labelled_by_what_they_change_and_each_tested(tiny_runs, tmp_path):
    """As the paper suite's point-robot groups: a main group, a c_mi sweep without the main value, and a
    local_prior variant; --vary names the set field, the swept one is a variant field by itself."""
    main, pearl = tiny_runs["globex"], tiny_runs["pearl"]
    prior = copy_run(main, str(tmp_path / "prior"), config={"local_prior": "normal"})
    sweep = copy_run(main, str(tmp_path / "sweep"))
    record = json.load(open(os.path.join(sweep, "config.json")))
    record["sweep"] = {"c_mi": [0.0, 0.2]}
    record["runs"] = [{"seed": s, "c_mi": c} for c in (0.0, 0.2) for s in (0, 1)]
    json.dump(record, open(os.path.join(sweep, "config.json"), "w"))
    rows = [dict(r, c_mi=c) for c in (0.0, 0.2) for r in rows_of(main)]
    open(os.path.join(sweep, "metrics.jsonl"), "w").writelines(json.dumps(r) + "\n" for r in rows)
    assert run_report([main, prior, sweep, pearl], tmp_path / "out", "--vary", "local_prior") == 0
    table = read_csv(tmp_path / "out" / "table.csv")
    assert [r["group"] for r in table] == ["globex", "globex, c_mi=0", "globex, c_mi=0.2",
                                           "globex, local_prior=normal", "pearl"]
    assert all(r["baseline"] == "pearl" and r["test"] == "paired" for r in table[:4])
    # The c_mi=0 runs are copies of the main runs' rows: the same statistics.
    assert table[1]["adapt_return_mean"] == table[0]["adapt_return_mean"]


def test_seeds_keeps_only_the_named_seeds(tiny_runs, tmp_path, capsys):
    whole = tiny_runs["globex"]
    one = copy_run(whole, str(tmp_path / "one"), seeds={1})
    assert run_report([whole, tiny_runs["pearl"]], tmp_path / "a", "--seeds", "1") == 0
    assert run_report([one, copy_run(tiny_runs["pearl"], str(tmp_path / "p1"), seeds={1})], tmp_path / "b") == 0
    a, b = read_csv(tmp_path / "a" / "table.csv"), read_csv(tmp_path / "b" / "table.csv")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("run_dirs", "dirs")} for r in rows]  # noqa: E731
    assert [r["seeds"] for r in a] == ["1", "1"] and strip(a) == strip(b)
    for bad, message in (("7", "seeds: no run of"), ("x", "seeds: expected")):
        assert run_report([whole], tmp_path / "c", "--seeds", bad) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith(f"error: {message}"), err


# ---- experiments.parity: a setting against its reference, paired over seeds ----------------------------------


def parity_pair(tiny_runs, tmp_path, base_values, new_values, new_config=None, name="p"):
    """The GLOBEX tiny run twice: matmul_precision=highest with adapt_return base_values[seed] at every epoch, and
    high with new_values[seed] (either may be a function of (seed, epoch))."""
    def value(v):
        return (lambda r: {"adapt_return": v(r["seed"], r["epoch"]) if callable(v) else v[r["seed"]]})

    base = copy_run(tiny_runs["globex"], str(tmp_path / f"{name}-base"), config={"matmul_precision": "highest"},
                    row_extra=value(base_values))
    new = copy_run(tiny_runs["globex"], str(tmp_path / f"{name}-new"),
                   config=dict({"matmul_precision": "high"}, **(new_config or {})), row_extra=value(new_values))
    return base, new


def run_parity(base, new, *extra) -> int:
    from experiments import parity

    return parity.main([str(base), str(new), "--field", "matmul_precision", *extra])


def test_parity_by_hand_passes_within_the_margin(tiny_runs, tmp_path, capsys):
    # d = new - base = (-0.5, -0.1): mean -0.3, sd 0.2 sqrt(2), t = -0.3 / (0.2) = -1.5 on 1 degree of freedom.
    base, new = parity_pair(tiny_runs, tmp_path, {0: -10.0, 1: -12.0}, {0: -10.5, 1: -12.1})
    assert run_parity(base, new, "--out", str(tmp_path / "out")) == 0
    r = json.load(open(tmp_path / "out" / "parity.json"))
    assert r["seeds"] == [0, 1] and r["epoch"] == EPOCHS
    assert r["base"] == pytest.approx([-10, -12]) and r["new"] == pytest.approx([-10.5, -12.1])
    assert r["mean_difference"] == pytest.approx(-0.3)
    assert r["t"] == pytest.approx(-1.5)
    assert r["p"] == pytest.approx(t_sf_df1(1.5))  # P(T < -1.5) = P(T > 1.5), about 0.187
    half = math.tan(math.pi * (0.975 - 0.5)) * 0.2 * math.sqrt(2) / math.sqrt(2)  # t_{0.975, 1} = tan(0.475 pi)
    assert r["difference_ci"] == pytest.approx([-0.3 - half, -0.3 + half])
    assert r["margin_floor"] == pytest.approx(-0.05 * 11)
    assert r["setting"] == {"base": {"matmul_precision": "highest"}, "new": {"matmul_precision": "high"}}
    assert r["verdict"] == "not detectably worse"
    md = (tmp_path / "out" / "parity.md").read_text()
    assert "| 0 | -10.00 | -10.50 | -0.50 |" in md and "not detectably worse" in md
    assert md in capsys.readouterr().out


@pytest.mark.parametrize("new_values, fails", [
    ({0: -10.3, 1: -12.31}, "test"),  # d = (-0.3, -0.31): within the margin, but t = -61, p = 0.005
    ({0: -12.0, 1: -11.6}, "margin"),  # d = (-2, +0.4): t = -0.667, p = 0.31, but the mean -0.8 < -0.55
])
def test_parity_fails_on_the_test_or_on_the_margin(tiny_runs, tmp_path, new_values, fails):
    from experiments import parity

    base, new = parity_pair(tiny_runs, tmp_path, {0: -10.0, 1: -12.0}, new_values)
    assert run_parity(base, new) == 1
    r = parity.parity(base, new, ["matmul_precision"])
    assert r["verdict"] == "worse"
    assert (r["test_passes"], r["margin_passes"]) == ((False, True) if fails == "test" else (True, False))
    if fails == "margin":
        assert r["p"] == pytest.approx(t_sf_df1(0.8 / (2.4 / 2)))


def test_parity_cuts_both_sides_at_epochs(tiny_runs, tmp_path):
    from experiments import parity

    # The new side collapses at the last epoch only: compared at epoch EPOCHS - 1, it is not worse.
    base, new = parity_pair(tiny_runs, tmp_path, {0: -10.0, 1: -12.0},
                            lambda s, e: -100.0 if e == EPOCHS else -10.0 - 2 * s, new_config={"epochs": 99})
    assert parity.parity(base, new, ["matmul_precision"], epochs=EPOCHS - 1)["verdict"] == "not detectably worse"
    assert parity.parity(base, new, ["matmul_precision"], epochs=EPOCHS)["verdict"] == "worse"


@pytest.mark.parametrize("new_scope, ok", [("all", True), ("critics", False)])
def test_parity_reads_a_field_the_base_predates_as_its_default(tiny_runs, tmp_path, capsys, new_scope, ok):
    """A base run made before compute_dtype_scope existed (its config.json lacks it) pairs with a run at the
    field's default, and not with one at another value unless that field is named."""
    values = {0: -10.0, 1: -12.0}
    base, new = parity_pair(tiny_runs, tmp_path, values, values, new_config={"compute_dtype_scope": new_scope})
    path = os.path.join(base, "config.json")
    record = json.load(open(path))
    del record["config"]["compute_dtype_scope"]
    json.dump(record, open(path, "w"))
    assert run_parity(base, new) == (0 if ok else 2)
    if not ok:
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: compute_dtype_scope: ") and "'all'" in err and "'critics'" in err, err


@pytest.mark.parametrize("case, message", [
    ("other-field", "beta_g: "),
    ("epochs-field", "epochs: "),
    ("same", "field: "),
    ("seeds", "seeds: "),
    ("too-few", "epochs: "),
    ("beyond", "epochs: asked for epoch"),
])
def test_parity_bad_input_is_one_line_and_exit_2(tiny_runs, tmp_path, capsys, case, message):
    values = {0: -10.0, 1: -12.0}
    extra = []
    if case == "other-field":
        base, new = parity_pair(tiny_runs, tmp_path, values, values, new_config={"beta_g": 7.0})
    elif case == "epochs-field":
        base, new = parity_pair(tiny_runs, tmp_path, values, values, new_config={"epochs": 99})
    elif case == "same":
        base, new = parity_pair(tiny_runs, tmp_path, values, values, new_config={"matmul_precision": "highest"})
    elif case == "seeds":
        base, _ = parity_pair(tiny_runs, tmp_path, values, values)
        new = copy_run(tiny_runs["globex"], str(tmp_path / "one"), seeds={0}, config={"matmul_precision": "high"})
    else:
        base, new = parity_pair(tiny_runs, tmp_path, values, values)
        extra = ["--epochs", "5" if case == "too-few" else str(EPOCHS + 1)]
    assert run_parity(base, new, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {message}"), err


def test_epochs_cuts_every_run_and_equals_a_report_of_the_truncated_rows(tiny_runs, tmp_path, capsys):
    cut = EPOCHS - 2
    truncated = {}
    for algo, src in tiny_runs.items():
        d = copy_run(src, str(tmp_path / f"t-{algo}"))
        rows = [r for r in rows_of(d) if r["epoch"] <= cut]
        open(os.path.join(d, "metrics.jsonl"), "w").writelines(json.dumps(r) + "\n" for r in rows)
        truncated[algo] = d
    # The PEARL side also ran 3 epochs longer (a group ahead of the other): the cut aligns it.
    longer = copy_run(tiny_runs["pearl"], str(tmp_path / "longer"),
                      row_extra=lambda r: {"adapt_return": r["adapt_return"] + (1000.0 if r["epoch"] > cut else 0)})
    assert run_report([tiny_runs["globex"], longer], tmp_path / "a", "--epochs", str(cut)) == 0
    assert run_report(list(truncated.values()), tmp_path / "b") == 0
    drop = ("run_dirs", "dirs")
    a = [{k: v for k, v in r.items() if k not in drop} for r in read_csv(tmp_path / "a" / "table.csv")]
    b = [{k: v for k, v in r.items() if k not in drop} for r in read_csv(tmp_path / "b" / "table.csv")]
    assert a == b and all(r["epochs"] == str(cut) for r in a)
    assert float(a[0]["adapt_return_mean"]) == pytest.approx(
        np.mean(list(final_by_seed(truncated[a[0]["algo"]]).values())))
    assert "no Fig. 4: cut at epoch" in (tmp_path / "a" / "table.md").read_text()
    assert run_report([tiny_runs["globex"]], tmp_path / "c", "--epochs", str(EPOCHS + 1)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: epochs: ") and f"ends at epoch {EPOCHS}, before epoch {EPOCHS + 1}" in err, err


def test_every_algorithm_gets_its_own_colour():
    import matplotlib.colors

    from experiments import figures
    from experiments.rundirs import Group

    groups = [Group("cheetah-vel-sparse", a, "paper", (), []) for a in ("globex", "globex-metacure", "metacure",
                                                                         "pearl")]
    colours = figures._colours(groups)
    assert len({matplotlib.colors.to_hex(colours[g.algo]) for g in groups}) == 4
    assert colours["globex"] == figures.ALGO_COLOURS["globex"] and colours["pearl"] == figures.ALGO_COLOURS["pearl"]
