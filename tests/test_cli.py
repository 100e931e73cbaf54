"""The command line: a tiny run's outputs, and clear one-line errors for bad input."""

import json
import os

import pytest

from experiments.train import main


def test_tiny_run_writes_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["--env", "point-robot", "--algo", "pearl", "--preset", "tiny", "--seeds", "0", "--epochs", "2",
                 "--set", "grad_steps_per_epoch=3", "--out", str(out), "--quiet"])
    assert code == 0
    for name in ("config.json", "metrics.jsonl", "metrics.csv", "summary.json", "learning_curve.png",
                 "trajectories.png"):
        assert os.path.getsize(out / name) > 0, name
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert [r["epoch"] for r in rows] == [1, 2]
    need = {"epoch", "seed", "env_steps", "grad_steps", "wall_s", "adapt_return", "adapt_return_std",
            "explore_return", "loss/q", "loss/v", "loss/policy", "loss/kl_g", "evictions"}
    assert need <= set(rows[0])
    assert rows[1]["grad_steps"] == 6
    cfg = json.load(open(out / "config.json"))
    assert cfg["config"]["algo"] == "pearl" and cfg["config"]["grad_steps_per_epoch"] == 3
    summary = json.load(open(out / "summary.json"))
    assert summary["runs"][0]["final_adapt_return"] == rows[-1]["adapt_return"]
    # An existing run directory is not overwritten by accident.
    assert main(["--preset", "tiny", "--out", str(out), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err


BAD = [
    (["--env", "no-such-env"], "env"),
    (["--algo", "maml"], "algo"),
    (["--preset", "huge"], "preset"),
    (["--set", "no_such_field=1"], "no_such_field"),
    (["--set", "batch_size=abc"], "batch_size"),
    (["--set", "batch_size=2.5"], "batch_size"),
    (["--set", "meta_batch=0"], "meta_batch"),
    (["--set", "latent_dim=-3"], "latent_dim"),
    (["--set", "context_batch=100000"], "context_batch"),
    (["--set", "batch_size=100000"], "batch_size"),
    (["--set", "exploration_episodes=0"], "exploration_episodes"),
    (["--set", "local_prior=uniform"], "local_prior"),
    (["--set", "gamma=1.5"], "gamma"),
    (["--sweep", "meta_batch=2,4"], "meta_batch"),
    (["--sweep", "c_mi=0,abc"], "c_mi"),
    (["--sweep", "c_mi"], "sweep"),
    (["--seeds", "0,x"], "seeds"),
    (["--seeds", "-1"], "seeds"),
    (["--epochs", "0"], "epochs"),
]


@pytest.mark.parametrize("args,field", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_exits_2_with_one_line_naming_the_field(args, field, tmp_path, capsys):
    code = main(["--preset", "tiny", "--out", str(tmp_path / "x"), "--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert field in err
    assert not os.path.exists(tmp_path / "x" / "metrics.jsonl")  # nothing compiled or written
