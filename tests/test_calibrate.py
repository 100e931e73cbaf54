"""experiments.calibrate: the weight is chosen on the calibration seeds alone, and the comparison at the chosen
weights is the paired t-test recomputed from the metrics; bad input is one line and exit 2."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
from scipy import stats as sps

from experiments import calibrate
from tests.conftest import tiny_config

SEEDS, CALIB, WEIGHTS, EPOCHS = [0, 1, 2], [100, 101], [0.1, 1.0, 4.0], 12


def write_run_dir(path, algo, fields, rng, offset, chain=True):
    """A run directory as experiments.train writes it (config.json, metrics.jsonl): `algo` swept over `fields`
    (tied) at WEIGHTS, seeds SEEDS + CALIB, adapt_return drawn around `offset(weight, seed)`."""
    os.makedirs(path)
    cfg, _ = tiny_config(algo=algo)
    sweep = {",".join(fields): WEIGHTS}  # as train records a tied sweep (`--sweep beta_g,beta_l=...`)
    runs = [dict(seed=s, **{f: w for f in fields}) for s in SEEDS + CALIB for w in WEIGHTS]
    record = dict(config=cfg.to_dict(), preset="tiny", seeds=SEEDS + CALIB, sweep=sweep, runs=runs,
                  versions={"jax": "x"}, device="cpu")
    json.dump(record, open(os.path.join(path, "config.json"), "w"))
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        for e in range(1, EPOCHS + 1):
            for r in runs:
                w, s = r[fields[0]], r["seed"]
                row = dict(epoch=e, **r, adapt_return=float(offset(w, s) + rng.normal()))
                if chain:
                    row["adapt_return_chain"] = float(offset(w, s) - 1 + rng.normal())
                f.write(json.dumps(row) + "\n")
    return str(path)


def last10(path, algo_fields, weight, seeds, key):
    rows = [json.loads(line) for line in open(os.path.join(path, "metrics.jsonl"))]
    out = []
    for s in seeds:
        mine = sorted((r for r in rows if r["seed"] == s and r[algo_fields[0]] == weight), key=lambda r: r["epoch"])
        out.append(np.mean([r[key] for r in mine[-10:]]))
    return np.array(out)


@pytest.fixture
def grid(tmp_path):
    rng = np.random.default_rng(0)
    # GLOBEX is best at 4 on the calibration seeds but at 0.1 on the compared ones: the choice must follow the
    # calibration seeds. PEARL is best at 1 on both.
    globex = write_run_dir(tmp_path / "globex", "globex", ["beta_g", "beta_l"], rng,
                           lambda w, s: (-10 + w if s >= 100 else -10 - w))
    pearl = write_run_dir(tmp_path / "pearl", "pearl", ["beta_g"], rng, lambda w, s: -14 - abs(w - 1))
    return globex, pearl


def test_the_weight_is_chosen_on_the_calibration_seeds_and_compared_on_the_others(grid, tmp_path, capsys):
    globex, pearl = grid
    out = tmp_path / "out"
    assert calibrate.main([globex, pearl, "--out", str(out), "--field", "beta_g", "--calibration-seeds", "100,101",
                           "--seeds", "0,1,2"]) == 0
    chosen = json.load(open(out / "chosen.json"))
    means = {w: last10(globex, ["beta_g"], w, CALIB, "adapt_return").mean() for w in WEIGHTS}
    assert chosen["point-robot"]["globex"] == max(means, key=means.get) == 4.0
    assert chosen["point-robot"]["pearl"] == 1.0
    calib_rows = list(csv.DictReader(open(out / "calibration.csv")))
    assert len(calib_rows) == 2 * len(WEIGHTS)
    for r in calib_rows:
        if r["algo"] == "globex":
            assert float(r["mean"]) == pytest.approx(means[float(r["value"])])
            assert (r["chosen"] == "True") == (float(r["value"]) == 4.0)
    rows = {(r["algo"], r["metric"]): r for r in csv.DictReader(open(out / "comparison.csv"))}
    assert set(rows) == {(a, m) for a in ("globex", "pearl") for m in ("adapt_return", "adapt_return_chain")}
    for metric in ("adapt_return", "adapt_return_chain"):
        a = last10(globex, ["beta_g"], 4.0, SEEDS, metric)
        b = last10(pearl, ["beta_g"], 1.0, SEEDS, metric)
        want = sps.ttest_rel(a, b, alternative="greater")
        row = rows[("globex", metric)]
        assert float(row["p"]) == pytest.approx(want.pvalue, abs=1e-4)
        assert float(row["t"]) == pytest.approx(want.statistic, abs=1e-3)
        assert float(row["mean"]) == pytest.approx(a.mean())
        assert row["epochs"] == str(EPOCHS) and row["seeds"] == "0,1,2"
        assert rows[("pearl", metric)]["p"] == ""  # the baseline is not tested against itself
    md = open(out / "comparison.md").read()
    assert "| point-robot | adapt_return | globex | 4 | 0,1,2 |" in md
    assert "point-robot: globex beta_g=4, pearl beta_g=1" in capsys.readouterr().out


@pytest.mark.parametrize("extra,message", [
    (["--calibration-seeds", "0,100"], "share 0"),
    (["--seeds", "0,7"], "no run of seed(s) 7"),
    (["--field", "c_mi"], "'c_mi' is not swept"),
    (["--baseline", "metacure"], "no metacure runs of point-robot"),
    (["--seeds", "0,-1"], "seeds: expected integers"),
])
def test_bad_input_is_one_line_and_exit_2(grid, tmp_path, capsys, extra, message):
    args = [*grid, "--out", str(tmp_path / "out"), "--field", "beta_g", "--calibration-seeds", "100,101"]
    assert calibrate.main(args + extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err


def test_the_calibrated_kl_weights_reach_every_preset_of_the_point_robots():
    from globex_jax.config import CALIBRATED_KL, make_config

    for env, chosen in CALIBRATED_KL.items():
        chosen_file = json.load(open(os.path.join(os.path.dirname(__file__), "..", "results", "point-robots",
                                                  "chosen.json")))
        assert chosen == chosen_file[env], env  # the presets hold what the committed calibration chose
        for preset in ("paper", "cpu", "tiny"):
            g, p = make_config(env, "globex", preset), make_config(env, "pearl", preset)
            assert (g.beta_g, g.beta_l) == (chosen["globex"], chosen["globex"])  # tied
            assert p.beta_g == chosen["pearl"]
            assert make_config(env, "globex", preset, {"beta_g": 3.0}).beta_g == 3.0  # an override still wins
    oracle = make_config("point-robot-oracle", "pearl", "cpu")
    assert oracle.beta_g == 0.1 and make_config("cheetah-vel", "globex", "cpu").beta_g == 0.01
