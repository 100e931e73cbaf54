"""The command line: a tiny run's outputs, and clear one-line errors for bad input and bad --resume."""

import json
import os
import shutil

import pytest

from experiments.probe import main as probe_main
from experiments.train import main
from tests.conftest import tiny_config


TINY_RUN = ["--env", "point-robot", "--preset", "tiny", "--seeds", "0", "--epochs", "2", "--set",
            "grad_steps_per_epoch=3", "--set", "num_test_tasks=4", "--quiet"]


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Two tiny runs of one seed (so the same test tasks): PEARL under eval_belief=chain, GLOBEX under reset."""
    root = tmp_path_factory.mktemp("runs")
    runs = dict(pearl=root / "pearl", globex=root / "globex")
    assert main([*TINY_RUN, "--algo", "pearl", "--set", "eval_belief=chain", "--out", str(runs["pearl"])]) == 0
    assert main([*TINY_RUN, "--algo", "globex", "--out", str(runs["globex"])]) == 0
    return runs


def test_tiny_run_writes_outputs(tiny_runs, capsys):
    out = tiny_runs["pearl"]
    for name in ("config.json", "metrics.jsonl", "metrics.csv", "summary.json", "learning_curve.png",
                 "trajectories.png"):
        assert os.path.getsize(out / name) > 0, name
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert [r["epoch"] for r in rows] == [1, 2]
    need = {"epoch", "seed", "env_steps", "grad_steps", "wall_s", "adapt_return", "adapt_return_std",
            "explore_return", "loss/q", "loss/v", "loss/policy", "loss/kl_g", "evictions",
            "adapt_return_chain", "adapt_return_std_chain", "explore_return_chain"}
    assert need <= set(rows[0])
    assert rows[1]["grad_steps"] == 6
    cfg = json.load(open(out / "config.json"))
    assert cfg["config"]["algo"] == "pearl" and cfg["config"]["grad_steps_per_epoch"] == 3
    summary = json.load(open(out / "summary.json"))
    assert summary["eval_belief"] == "chain"
    run = summary["runs"][0]  # the selected protocol's finals, and both protocols'
    assert run["final_adapt_return"] == run["final_adapt_return_chain"] == rows[-1]["adapt_return_chain"]
    assert run["final_adapt_return_reset"] == rows[-1]["adapt_return"]
    assert run["final_performance_chain"] == pytest.approx(sum(r["adapt_return_chain"] for r in rows) / 2)
    assert run["final_performance_reset"] == pytest.approx(sum(r["adapt_return"] for r in rows) / 2)
    plain = json.load(open(tiny_runs["globex"] / "summary.json"))["runs"][0]
    assert not any(k.endswith(("_chain", "_reset")) for k in plain)
    # The probe reads the same run back from its checkpoint: one table row per run, returns in the
    # point robot's range (each step scores between -6 and 0 inside the clipped [-5, 5] box).
    capsys.readouterr()
    assert probe_main([str(out), "--repeats", "1"]) == 0
    table = capsys.readouterr().out.strip().splitlines()
    assert table[0].startswith(f"{out}: epoch 2, 4 test tasks")
    assert table[1].startswith("| run | protocol | chain | own adaptation | rays | no context |")
    cells = [c.strip() for c in table[3].strip("|").split("|")]
    assert cells[0] == "seed 0" and len(table) == 4
    returns = [float(c) for c in cells[1:6]]
    assert all(-6 * 20 <= r <= 0 for r in returns), returns
    assert 0 <= float(cells[6]) <= 2 * 2.0  # two end points, each at most 20 x 0.1 from the origin
    # An existing run directory is not overwritten by accident.
    assert main(["--preset", "tiny", "--out", str(out), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_probe_of_a_directory_that_is_not_a_run_is_one_line(tmp_path, capsys):
    assert probe_main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "config.json not found" in err


def test_fig3_draws_both_runs_with_resampled_adaptations(tiny_runs, tmp_path, capsys):
    from experiments.plots import fig3_data
    from experiments.plots import main as plots_main

    out = tmp_path / "fig" / "fig3.png"
    out.parent.mkdir()
    assert plots_main(["fig3", str(tiny_runs["globex"]), str(tiny_runs["pearl"]), "--out", str(out),
                       "--tasks", "4"]) == 0
    for path in (out, out.with_suffix(".pdf")):
        assert os.path.getsize(path) > 10_000, path
    assert "note:" not in capsys.readouterr().err  # one seed: both runs share their test tasks
    for algo, run_dir in tiny_runs.items():
        data = fig3_data(str(run_dir), 4)
        assert data["algo"] == algo and data["adapt_position"].shape == (4, 10, 20, 2)
        assert data["explore_position"].shape == (4, 2, 20, 2)
        # Every task's 10 adaptation trajectories differ from one another. PEARL's policy sees no z_l and acts
        # deterministically, so there only the resampled z_g can make them differ.
        for task in data["adapt_position"]:
            flat = task.reshape(10, -1)
            assert len({row.tobytes() for row in flat}) == 10, algo


FIG3_BAD = [
    (["--tasks", "3"], "tasks"),
    (["--tasks", "7"], "tasks"),
    (["--tasks", "four"], "tasks"),
    (["--out", "/no/such/dir/fig3.png"], "out"),
    (["--tasks", "4", "--member-globex", "seed=3"], "member"),
    (["--member-pearl", "beta_g"], "member"),
    (["--tasks", "4", "--member-globex", "seed=0,beta_g=4"], "member"),
]


def test_fig3_member_picks_the_run_by_seed_and_swept_values():
    from experiments.plots import member_index, parse_member
    from globex_jax.run import make_specs

    specs = make_specs([0, 1], {"beta_g": [0.01, 4.0]})
    for i, s in enumerate(specs):
        text = ",".join(f"{k}={v}" for k, v in s.as_dict().items())
        assert member_index(specs, parse_member(text), "d") == i
    assert member_index(specs, None, "d") == 0
    assert specs[member_index(specs, parse_member("beta_g=4,seed=1"), "d")].as_dict() == {"seed": 1, "beta_g": 4.0}


@pytest.mark.parametrize("args,field", FIG3_BAD, ids=[" ".join(a) for a, _ in FIG3_BAD])
def test_fig3_bad_input_exits_2_with_one_line_naming_the_flag(args, field, tiny_runs, capsys):
    code = plots_main_fig3(tiny_runs, args)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith(f"error: {field}:")


def test_fig3_refuses_more_test_tasks_than_a_run_has(tiny_runs, tmp_path, capsys):
    small = tmp_path / "two-tasks"
    assert main([*TINY_RUN, "--algo", "pearl", "--set", "num_test_tasks=2", "--out", str(small)]) == 0
    capsys.readouterr()
    assert plots_main_fig3(dict(globex=tiny_runs["globex"], pearl=small), ["--tasks", "4"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: tasks:") and "has 2" in err


def plots_main_fig3(runs, args):
    from experiments.plots import main as plots_main

    return plots_main(["fig3", str(runs["globex"]), str(runs["pearl"]), *args])


def test_probe_scripted_episode_goes_to_the_circle_and_stops():
    import jax
    import jax.numpy as jnp

    from envs.base import take_task
    from envs.point_robot import PointRobot
    from experiments.probe import scripted_episode

    env = PointRobot()
    task = take_task(env.sample_tasks(jax.random.PRNGKey(0), 1), 0)
    angle = jnp.arctan2(task.goal[1], task.goal[0])
    ctx = scripted_episode(env, task, angle, use_next_obs=True)  # (s, a, r, s') rows, s = (x, y, d)
    assert ctx.shape == (20, 9)
    s, a, r, s_next = ctx[:, :3], ctx[:, 3:5], ctx[:, 5], ctx[:, 6:]
    assert jnp.allclose(jnp.linalg.norm(s_next[:, :2], axis=-1)[9:], 1.0, atol=1e-5)  # on the circle from step 10
    assert jnp.allclose(s[1:], s_next[:-1]) and jnp.allclose(a[10:], 0.0)
    assert jnp.allclose(s_next[:10, :2], s[:10, :2] + 0.1 * a[:10], atol=1e-6)
    assert jnp.allclose(r, -(1.0 - jnp.minimum(0.1 * jnp.arange(1, 21), 1.0)), atol=1e-5)  # aimed at the goal
    assert jnp.allclose(s_next[:, 2], -r, atol=1e-6) and s[0, 2] == pytest.approx(1.0)  # d as the env gives it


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
    (["--set", "eval_belief=sometimes"], "eval_belief"),
    (["--set", "gamma=1.5"], "gamma"),
    (["--sweep", "meta_batch=2,4"], "meta_batch"),
    (["--sweep", "c_mi=0,abc"], "c_mi"),
    (["--sweep", "c_mi"], "sweep"),
    (["--seeds", "0,x"], "seeds"),
    (["--seeds", "-1"], "seeds"),
    (["--epochs", "0"], "epochs"),
    (["--compile-cache", "somewhere", "--no-compile-cache"], "compile-cache"),
    # jax.random.PRNGKey keeps 32 bits: 2**32 would silently be seed 0's run.
    (["--seeds", str(2**32)], "seeds"),
    (["--seeds", ""], "seeds"),
    (["--seeds", "0,0"], "seeds"),
    (["--sweep", "c_mi=0,0.1", "--set", "c_mi=0.2"], "c_mi"),
    (["--sweep", "c_mi=0.1,0.1"], "c_mi"),
    (["--sweep", "beta_g,beta_g=0.1,1"], "beta_g"),
    (["--sweep", "beta_g,meta_batch=1,2"], "meta_batch"),
    (["--sweep", "beta_g,beta_l=0.1,1", "--sweep", "beta_l=2,3"], "beta_l"),
    (["--algo", "pearl", "--sweep", "c_mi=0,0.1"], "c_mi"),
    (["--algo", "pearl", "--sweep", "lr_mi=1e-4,3e-4"], "lr_mi"),
    (["--set", "c_mi="], "c_mi"),
    (["--set", "rl_hidden=32,0"], "rl_hidden"),
    (["--set", "beta_g=nan"], "beta_g"),
    (["--set", "matmul_precision=fast"], "matmul_precision"),
    (["--stop-after", "3"], "stop-after"),  # the tiny preset runs 2 epochs
    (["--stop-after", "x"], "stop-after"),
    (["--epochs", "2.5"], "epochs"),
    # more rows per task than int32 indices reach
    (["--epochs", "100000000"], "epochs"),
    # buffers of about 90 GiB: refused from the state's shapes, quoting the estimate
    (["--epochs", "20000000", "--set", "num_train_tasks=100"], "memory"),
    (["--config", "no-such-config.json"], "config"),
    (["--env", "cheetah-vel", "--config", "no-such-config.json"], "config"),
]


@pytest.mark.parametrize("args,field", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_exits_2_with_one_line_naming_the_field(args, field, tmp_path, capsys):
    code = main(["--preset", "tiny", "--out", str(tmp_path / "x"), "--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert field in err
    assert not os.path.exists(tmp_path / "x" / "metrics.jsonl")  # nothing compiled or written


@pytest.fixture
def saved_run(tmp_path):
    """A run directory holding only the config.json the CLI writes: enough for every refusal below."""
    out = tmp_path / "saved"
    out.mkdir()
    cfg, _ = tiny_config()
    with open(out / "config.json", "w") as f:
        json.dump(dict(config=cfg.to_dict(), preset="tiny", seeds=[0], sweep={}, runs=[{"seed": 0}]), f)
    return out


RESUME_CONFLICTS = [
    (["--set", "c_mi=0.5"], "c_mi"),
    (["--set", "rl_hidden=32,32"], "rl_hidden"),
    (["--epochs", "10"], "epochs"),
    (["--env", "cheetah-vel"], "env"),
    (["--algo", "pearl"], "algo"),
    (["--preset", "cpu"], "preset"),
    (["--seeds", "0,1"], "seeds"),
    (["--sweep", "c_mi=0,0.1"], "sweep"),
    (["--overwrite"], "overwrite"),
    (["--out", "elsewhere"], "out"),
    (["--set", "no_such_field=1"], "no_such_field"),
    (["--stop-after", "0"], "stop-after"),
]


@pytest.mark.parametrize("args,field", RESUME_CONFLICTS, ids=[" ".join(a) for a, _ in RESUME_CONFLICTS])
def test_resume_refuses_a_flag_that_conflicts_with_the_saved_config(args, field, saved_run, capsys):
    code = main(["--resume", str(saved_run), "--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert field in err
    assert os.listdir(saved_run) == ["config.json"]  # refused before anything was touched


def test_resume_accepts_flags_that_repeat_the_saved_config(saved_run, capsys):
    code = main(["--resume", str(saved_run), "--quiet", "--set", "c_mi=0.1", "--preset", "tiny", "--seeds", "0",
                 "--env", "point-robot", "--out", str(saved_run)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: checkpoint: no complete checkpoint")  # got past the flags


BAD_RUN_DIRS = [
    ("missing", "is not a directory"),
    ("no-config", "config.json not found"),
    ("not-json", "is not valid JSON"),
    ("unknown-field", "unknown config field(s): bogus"),
    ("bad-value", "batch_size: must be positive"),
]


@pytest.mark.parametrize("case,expect", BAD_RUN_DIRS, ids=[c for c, _ in BAD_RUN_DIRS])
def test_resume_of_a_bad_run_directory_is_a_clear_error(case, expect, saved_run, capsys):
    saved = json.load(open(saved_run / "config.json"))
    if case == "missing":
        shutil.rmtree(saved_run)
    elif case == "no-config":
        os.remove(saved_run / "config.json")
    elif case == "not-json":
        (saved_run / "config.json").write_text('{"config": ')
    elif case == "unknown-field":
        saved["config"]["bogus"] = 1
        json.dump(saved, open(saved_run / "config.json", "w"))
    elif case == "bad-value":
        saved["config"]["batch_size"] = 0
        json.dump(saved, open(saved_run / "config.json", "w"))
    code = main(["--resume", str(saved_run), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and expect in err


@pytest.mark.slow  # two CLI processes, one compiling into an empty cache: about 30 s
def test_the_cli_fills_its_persistent_compilation_cache(tmp_path):
    """A run stores its compiled programs in --compile-cache, so a rerun or a resume does not compile again.
    A process of its own: JAX fixes the cache directory at its first compile, which in this process is long past."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["PYTHONPATH"] = root
    cmd = [sys.executable, "-m", "experiments.train", "--preset", "tiny", "--epochs", "1", "--quiet",
           "--out", str(tmp_path / "run"), "--compile-cache", str(cache)]
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert cache.is_dir() and any(p.is_file() for p in cache.rglob("*"))
