"""experiments.report's Fig. 4 (from embeddings.npz) and ablation figures (Figs. 7-10) on a tiny GLOBEX run:
every file written, the bar charts' plotted values recomputed from metrics.jsonl, the ablations found by the
variant fields, and run directories without embeddings noted."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from experiments import figures, report
from experiments.rundirs import group_runs, load_run_dir

EPOCHS = 12  # more than the 10 evaluations that final performance averages
TASKS = 6  # test tasks of embeddings.npz
C_MI = (0.0, 0.1)
T1 = math.tan(math.pi * 0.475)  # the 97.5% Student-t quantile at 1 degree of freedom (2 seeds)


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    """A tiny GLOBEX point-robot run, seeds 0 and 1 crossed with c_mi 0 and 0.1, and its embeddings.npz."""
    from experiments.evaluate import main as evaluate
    from experiments.train import main as train

    run = str(tmp_path_factory.mktemp("figures") / "sweep")
    assert train(["--env", "point-robot", "--algo", "globex", "--preset", "tiny", "--seeds", "0,1", "--epochs",
                  str(EPOCHS), "--set", "grad_steps_per_epoch=2", "--sweep", "c_mi=0,0.1", "--out", run,
                  "--quiet"]) == 0
    assert evaluate([run, "--tasks", "test", "--num-tasks", str(TASKS), "--embeddings"]) == 0
    return run


def rows_of(run_dir: str) -> list[dict]:
    return [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]


def final_by_seed(rows: list[dict]) -> dict[int, float]:
    """Recomputed from metrics rows: each seed's mean adapt_return over its last 10 evaluations."""
    out = {}
    for seed in sorted({r["seed"] for r in rows}):
        mine = sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["epoch"])[-10:]
        out[seed] = sum(r["adapt_return"] for r in mine) / len(mine)
    return out


def single_run(sweep: str, dst: str, c_mi: float, config=None, offset: float = 0.0, relabel=None) -> str:
    """A run directory of one c_mi value of the sweep, without the sweep: its config.json (with `config` set)
    and its metrics rows (adapt_return shifted by `offset`, seeds renamed by `relabel`); no embeddings."""
    os.makedirs(dst)
    record = json.load(open(os.path.join(sweep, "config.json")))
    record["sweep"] = {}
    record["config"].update(dict(c_mi=c_mi, **(config or {})))
    relabel = relabel or {}
    record["runs"] = [{"seed": relabel.get(r["seed"], r["seed"])} for r in record["runs"] if r["c_mi"] == c_mi]
    record["seeds"] = [r["seed"] for r in record["runs"]]
    rows = []
    for r in rows_of(sweep):
        if r["c_mi"] == c_mi:
            r = {k: v for k, v in r.items() if k != "c_mi"}
            rows.append(dict(r, seed=relabel.get(r["seed"], r["seed"]), adapt_return=r["adapt_return"] + offset))
    json.dump(record, open(os.path.join(dst, "config.json"), "w"))
    open(os.path.join(dst, "metrics.jsonl"), "w").writelines(json.dumps(r) + "\n" for r in rows)
    return dst


def assert_figure(path: str) -> None:
    assert os.path.getsize(path) > 1000, path
    magic = b"\x89PNG\r\n\x1a\n" if path.endswith(".png") else b"%PDF-"
    assert open(path, "rb").read(len(magic)) == magic, path


def assert_bars_recomputed(bars, rows_by_value: list[list[dict]]) -> None:
    """Each drawn bar is the mean over seeds of the recomputed final performance, its error bar the t interval."""
    assert len(bars) == len(rows_by_value)
    for bar, rows in zip(bars, rows_by_value):
        f = final_by_seed(rows)
        assert bar.seeds == sorted(f)
        a, b = f[0], f[1]
        mean, half = (a + b) / 2, T1 * abs(a - b) / 2
        assert bar.height == pytest.approx(mean, rel=1e-6)
        assert (bar.low, bar.high) == (pytest.approx(mean - half, rel=1e-6), pytest.approx(mean + half, rel=1e-6))


def test_report_draws_fig4_and_fig7_from_a_swept_run(sweep_run, tmp_path, capsys):
    out = tmp_path / "report"
    assert report.main([sweep_run, "--out", str(out), "--bootstrap-reps", "200"]) == 0
    stdout = capsys.readouterr().out
    names = set(os.listdir(out))
    expected = {"table.md", "table.csv"} | {
        f"{stem}.{ext}" for ext in ("png", "pdf") for stem in (
            "fig5_curves", "fig7_c_mi_point-robot",
            "fig4_point-robot_globex_c_mi-0_tsne", "fig4_point-robot_globex_c_mi-0_local",
            "fig4_point-robot_globex_c_mi-0.1_tsne", "fig4_point-robot_globex_c_mi-0.1_local")}
    assert names == expected
    for name in expected - {"table.md", "table.csv"}:
        assert_figure(str(out / name))
        assert str(out / name) in stdout
    md = open(out / "table.md").read()
    assert "## Figures" in md and "`fig7_c_mi_point-robot.png`" in md and "Fig. 7 (MI ablation)" in md
    assert "no Fig. 4 from" not in md


def test_ablation_bars_are_the_recomputed_final_performance(sweep_run, tmp_path):
    groups = group_runs(load_run_dir(sweep_run))
    (ab,) = figures.ablation_figures(groups, str(tmp_path))
    assert (ab.number, ab.name, ab.fields, ab.env, ab.algo) == (7, "c_mi", ("c_mi",), "point-robot", "globex")
    assert ab.stem == "fig7_c_mi_point-robot" and [b.label for b in ab.bars] == ["c_mi=0", "c_mi=0.1"]
    rows = rows_of(sweep_run)
    assert_bars_recomputed(ab.bars, [[r for r in rows if r["c_mi"] == c] for c in C_MI])
    for path in ab.paths:
        assert_figure(path)


def test_fig4_tsne_and_local_embedding(sweep_run, tmp_path):
    emb = np.load(os.path.join(sweep_run, "embeddings.npz"))
    groups = group_runs(load_run_dir(sweep_run))
    drawn, notes = figures.embedding_figures(groups, str(tmp_path))
    assert notes == [] and [f.group.label for f in drawn] == ["globex, c_mi=0", "globex, c_mi=0.1"]
    runs = [json.loads(str(s)) for s in emb["runs"]]
    for f in drawn:
        assert f.colour_by == str(emb["param_name"]) == "goal angle"
        assert [r.seed for r in f.runs] == [0, 1]
        for run, xy, tasks in zip(f.runs, f.coords, f.local_tasks):
            r = runs.index({"seed": run.seed, "c_mi": run.swept["c_mi"]})
            assert xy.shape == (TASKS, 2) and np.all(np.isfinite(xy))
            # fixed random_state: the same coordinates again
            assert np.array_equal(xy, figures.tsne(emb["zg_mu"][r]))
            # the tasks drawn along the episode span the goal angles: the lowest, the highest and between
            param = emb["param"][r]
            assert len(tasks) == figures.LOCAL_TASKS == 3
            assert tasks[0] == int(np.argmin(param)) and tasks[-1] == int(np.argmax(param))
        for path in f.paths:
            assert_figure(path)
    assert figures.tsne_perplexity(TASKS) == pytest.approx(5 / 3)
    assert figures.tsne_perplexity(2) == pytest.approx(1 / 3) and figures.tsne_perplexity(200) == 30.0


def test_directories_without_embeddings_are_noted_and_pearl_gets_the_tsne_only(sweep_run, tmp_path, capsys):
    # Seeds 2 and 3 of the c_mi=0.1 group, in a directory without embeddings.npz: merged into the group's
    # curves and table, left out of its Fig. 4 with a note.
    other = single_run(sweep_run, str(tmp_path / "more-seeds"), 0.1, relabel={0: 2, 1: 3})
    out = tmp_path / "out"
    assert report.main([sweep_run, other, "--out", str(out), "--bootstrap-reps", "200"]) == 0
    stdout = capsys.readouterr().out
    note = f"no Fig. 4 from {other}: no embeddings.npz there"
    assert f"note: {note}" in stdout and note in open(out / "table.md").read()
    assert "Fig. 4, point-robot, globex, c_mi=0.1 (seeds 0 1)" in open(out / "table.md").read()
    # An embeddings.npz without a local embedding (as PEARL's): the t-SNE only, and a note.
    pearl = single_run(sweep_run, str(tmp_path / "no-local"), 0.1, config={"algo": "pearl"})
    emb = dict(np.load(os.path.join(sweep_run, "embeddings.npz")))
    keep = [i for i, s in enumerate(emb["runs"]) if json.loads(str(s))["c_mi"] == 0.1]
    np.savez(os.path.join(pearl, "embeddings.npz"), zg_mu=emb["zg_mu"][keep], param=emb["param"][keep],
             param_name=emb["param_name"], runs=np.asarray([json.dumps({"seed": s}) for s in (0, 1)]))
    os.makedirs(tmp_path / "pearl-figs")
    drawn, notes = figures.embedding_figures(group_runs(load_run_dir(pearl)), str(tmp_path / "pearl-figs"))
    (f,) = drawn
    assert [os.path.basename(p) for p in f.paths] == ["fig4_point-robot_pearl_tsne.png",
                                                      "fig4_point-robot_pearl_tsne.pdf"]
    assert notes == ["point-robot, pearl: no Fig. 4 (b), since its embeddings.npz has no local embedding "
                     "(zl_mu; PEARL has none)"]
    # A damaged embeddings.npz: one line naming it, exit 2.
    open(os.path.join(pearl, "embeddings.npz"), "wb").write(b"not an npz")
    assert report.main([pearl, "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: embeddings: ") and "is damaged" in err


def test_figs_8_9_10_and_a_generic_ablation_are_found_by_the_variant_fields(sweep_run, tmp_path):
    """The paper suite's layout: a main group and variants set by --set, each departing in one ablation's
    fields; adapt_return shifted per variant so that each bar is told apart."""
    variants = {  # name -> (config, offset)
        "main": ({}, 0.0),
        "global-mean": ({"sample_global_embedding": False}, -1.0),
        "local-mean": ({"sample_local_embedding": False}, -2.0),
        "both-mean": ({"sample_global_embedding": False, "sample_local_embedding": False}, -3.0),
        "normal": ({"local_prior": "normal"}, -4.0),
        "gru": ({"local_encoder": "gru", "local_segment": 0}, -5.0),
        "grad3": ({"grad_steps_per_epoch": 3}, 1.0),
    }
    dirs = {name: single_run(sweep_run, str(tmp_path / name), 0.1, config, offset)
            for name, (config, offset) in variants.items()}
    vary = "sample_global_embedding,sample_local_embedding,local_prior,local_encoder,grad_steps_per_epoch"
    out = tmp_path / "out"
    assert report.main([*dirs.values(), "--out", str(out), "--vary", vary, "--bootstrap-reps", "200"]) == 0
    stems = {"fig8_local_encoder_point-robot": ["main", "gru"],
             "fig9_local_prior_point-robot": ["main", "normal"],
             "fig10_sample_embedding_point-robot": ["main", "global-mean", "local-mean", "both-mean"],
             "ablation_grad_steps_per_epoch_point-robot": ["main", "grad3"]}
    for stem in stems:
        for ext in ("png", "pdf"):
            assert_figure(str(out / f"{stem}.{ext}"))
    assert not any(n.startswith("fig7") for n in os.listdir(out))
    groups = group_runs([r for d in dirs.values() for r in load_run_dir(d)], vary.split(","))
    found = {ab.stem: ab for ab in figures.ablation_figures(groups, str(tmp_path))}
    assert set(found) == set(stems)
    base = [r for r in rows_of(sweep_run) if r["c_mi"] == 0.1]
    for stem, names in stems.items():
        shifted = [[dict(r, adapt_return=r["adapt_return"] + variants[n][1]) for r in base] for n in names]
        assert_bars_recomputed(found[stem].bars, shifted)
    assert [b.label for b in found["fig10_sample_embedding_point-robot"].bars] == [
        "GLOBEX (both sampled)", "global z not sampled", "local z not sampled", "both z not sampled"]
    assert [b.label for b in found["fig9_local_prior_point-robot"].bars] == [
        "previous step", "N(0, I)"]
    assert [b.label for b in found["fig8_local_encoder_point-robot"].bars] == [
        "MLP", "RNN (GRU)"]
