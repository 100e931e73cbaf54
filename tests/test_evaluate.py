"""experiments.evaluate on a tiny checkpoint, and the out-of-distribution task ranges."""

from __future__ import annotations

import json
import math
import types

import jax
import numpy as np
import pytest

from experiments.evaluate import main as evaluate_main
from experiments.evaluate import make_tasks
from experiments.train import main as train_main
from globex_jax.config import ConfigError
from globex_jax.run import RunSpec


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    assert train_main(["--preset", "tiny", "--seeds", "0,1", "--set", "eval_belief=chain", "--out", str(out),
                       "--quiet"]) == 0
    return out


def test_evaluate_writes_each_protocol_per_run_on_fresh_and_ood_tasks(tiny_run, capsys):
    assert evaluate_main([str(tiny_run), "--tasks", "test", "--num-tasks", "4", "--embeddings"]) == 0
    rec = json.load(open(tiny_run / "eval-test.json"))
    assert rec["tasks"] == "test" and rec["num_tasks"] == 4 and rec["epoch"] == 2
    assert [r["seed"] for r in rec["runs"]] == [0, 1]
    for r in rec["runs"]:
        # 20 steps, each scoring in [-6, 0] inside the clipped box: a real return, not a placeholder
        assert all(-120 <= r[k] <= 0 for k in ("adapt_return", "adapt_return_chain", "explore_return"))
        assert r["adapt_return"] != r["adapt_return_chain"] or r["explore_return"] != r["explore_return_chain"]
    emb = np.load(tiny_run / "embeddings.npz")
    assert emb["zg_mu"].shape == (2, 4, 5) and emb["zl_mu"].shape == (2, 4, 20, 5)
    assert emb["param"].shape == (2, 4) and emb["signal"].shape == (2, 4, 20)
    assert str(emb["param_name"]) == "goal angle" and str(emb["signal_name"]) == "distance to the goal"
    assert np.all((emb["param"] >= 0) & (emb["param"] < 2 * math.pi)) and np.all(emb["signal"] >= 0)
    # the same seed's fresh tasks again: the same record
    assert evaluate_main([str(tiny_run), "--tasks", "test", "--num-tasks", "4", "--out",
                          str(tiny_run / "again.json")]) == 0
    assert json.load(open(tiny_run / "again.json"))["runs"] == rec["runs"]
    assert evaluate_main([str(tiny_run), "--tasks", "ood", "--num-tasks", "3"]) == 0
    ood = json.load(open(tiny_run / "ood.json"))
    assert ood["task_range"].startswith("goals at radius 1.5") and len(ood["runs"]) == 2
    assert ood["runs"][0]["adapt_return"] != rec["runs"][0]["adapt_return"]
    capsys.readouterr()
    assert evaluate_main([str(tiny_run), "--tasks", "train", "--num-tasks", "99"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: num-tasks: the run has 3 training tasks, 99 asked for"


def test_evaluate_refuses_a_missing_directory_and_an_env_without_an_ood_range(tmp_path, capsys):
    assert evaluate_main([str(tmp_path / "none")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    from envs.registry import make_env

    exp = types.SimpleNamespace(env=make_env("cheetah-dir"), specs=[RunSpec(0)])
    with pytest.raises(ConfigError, match="cheetah-dir has no out-of-distribution range"):
        make_tasks(exp, None, 0, "ood", 2, 0)


def test_ood_ranges_lie_outside_the_training_ranges():
    from envs.registry import make_env

    key = jax.random.PRNGKey(3)
    goal = np.asarray(make_env("point-robot").sample_ood_tasks(key, 50).goal)
    assert np.allclose(np.linalg.norm(goal, axis=-1), 1.5, atol=1e-5)
    goal = np.asarray(make_env("sparse-point-robot").sample_ood_tasks(key, 50).goal)
    angle = np.mod(np.arctan2(goal[:, 1], goal[:, 0]), 2 * np.pi)
    assert np.all((angle >= np.pi - 1e-6) & (angle < 2 * np.pi)) and np.allclose(np.linalg.norm(goal, axis=-1), 1)
    for name, (lo, hi) in (("cheetah-vel", (2.0, 3.0)), ("cheetah-vel-sparse", (3.0, 4.0))):
        v = np.asarray(make_env(name).sample_ood_tasks(key, 50).velocity)
        assert np.all((v >= lo) & (v <= hi)) and v.std() > 0.1, name
    hopper = make_env("hopper-rand-params")
    scale = hopper.sample_ood_tasks(key, 2).scale
    from envs.rand_params import SCALED_FIELDS

    for field, base in SCALED_FIELDS.items():
        exponent = np.abs(np.log(np.asarray(scale[field])) / np.log(base))
        assert np.all((exponent >= 3 - 1e-4) & (exponent <= 4 + 1e-4)), field
