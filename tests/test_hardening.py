"""What a new user runs into: an --out that is not a run directory, two processes on one run directory,
TensorBoard's layout, the config record, --config, --print-config and --list-fields, and the progress line."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import struct
import subprocess
import sys
import time

import pytest

from experiments.train import main, progress_returns
from globex_jax.config import FIELD_DOCS, TRACED_FIELDS, Config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--preset", "tiny", "--quiet"]


def run_rows(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def swept_run(tmp_path_factory):
    """Two seeds x two sweep values of the tiny preset, 2 epochs."""
    out = tmp_path_factory.mktemp("swept") / "run"
    assert main([*TINY, "--seeds", "0,1", "--sweep", "beta_g=0.01,1", "--out", str(out)]) == 0
    return out


def test_an_out_that_is_a_file_or_under_one_is_refused_and_left_alone(tmp_path, capsys):
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    for out in (target, target / "run"):
        assert main([*TINY, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("error: out: ")
    # --overwrite does not make a file a run directory either
    assert main([*TINY, "--out", str(target), "--overwrite"]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert target.read_text() == "keep me" and os.listdir(tmp_path) == ["notes.txt"]


def test_a_refused_run_leaves_an_existing_directory_untouched(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "data.csv").write_text("1,2")
    assert main([*TINY, "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert os.listdir(out) == ["data.csv"]  # no lock file dropped into someone's directory


def test_the_memory_refusal_quotes_the_estimate(tmp_path, capsys):
    assert main([*TINY, "--epochs", "20000000", "--set", "num_train_tasks=100", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: memory: the training state of 1 run of this config takes about ")
    gib = float(err.split("takes about ")[1].split()[0])
    assert 60 < gib < 120  # about 1.6e9 rows of about 56 bytes
    assert not (tmp_path / "x").exists()


def _events(path):
    """(tag, step, value) of every scalar in a TensorBoard event file (TFRecord framing, Event protos)."""
    from tensorboardX.proto import event_pb2

    out = []
    with open(path, "rb") as f:
        while header := f.read(12):
            (length,) = struct.unpack("<Q", header[:8])
            event = event_pb2.Event.FromString(f.read(length))
            f.read(4)
            for v in event.summary.value:
                out.append((v.tag, event.step, v.simple_value))
    return out


def test_tensorboard_has_one_directory_per_run_and_tags_by_metric(swept_run):
    tb = swept_run / "tb"
    names = sorted(os.listdir(tb))
    assert names == ["seed_0-beta_g_0.01", "seed_0-beta_g_1", "seed_1-beta_g_0.01", "seed_1-beta_g_1"]
    rows = run_rows(swept_run)
    for name in names:
        files = os.listdir(tb / name)
        scalars = [e for f in files for e in _events(tb / name / f)]
        mine = [r for r in rows if name == f"seed_{r['seed']}-beta_g_{r['beta_g']:g}"]
        assert len(mine) == 2
        got = {(tag, step): value for tag, step, value in scalars}
        tags = {tag for tag, _ in got}
        assert {"adapt_return", "loss/q", "loss/kl_g", "explore_return", "evictions"} <= tags
        assert all("/" not in t or t.startswith("loss/") for t in tags)  # no step or wall time in a tag
        for r in mine:
            assert got[("adapt_return", r["env_steps"])] == pytest.approx(r["adapt_return"], rel=1e-6)
            assert got[("loss/q", r["env_steps"])] == pytest.approx(r["loss/q"], rel=1e-6)
        assert sorted({step for _, step in got}) == [r["env_steps"] for r in mine]


def test_config_json_records_the_commit_and_the_package_versions(swept_run):
    saved = json.load(open(swept_run / "config.json"))
    git = saved["git"]
    assert set(git) == {"commit", "dirty"}
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert git["commit"] == head and isinstance(git["dirty"], bool)
    assert {"jax", "mujoco", "mujoco-core", "mujoco-mjx", "brax"} <= set(saved["versions"])
    assert saved["sweep"] == {"beta_g": [0.01, 1.0]} and saved["seeds"] == [0, 1]


def test_config_file_repeats_a_run_and_its_flags_override_it(swept_run, tmp_path, capsys):
    again = tmp_path / "again"
    assert main(["--config", str(swept_run / "config.json"), "--out", str(again), "--quiet"]) == 0
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]  # noqa: E731
    assert strip(run_rows(again)) == strip(run_rows(swept_run))
    # --print-config shows what --config with overrides resolves to, and writes nothing
    capsys.readouterr()
    code = main(["--config", str(swept_run / "config.json"), "--seeds", "3", "--set", "gamma=0.9",
                 "--print-config", "--out", str(tmp_path / "not-made")])
    printed = json.loads(capsys.readouterr().out)
    assert code == 0 and not (tmp_path / "not-made").exists()
    assert printed["config"]["gamma"] == 0.9 and printed["seeds"] == [3]
    assert printed["runs"] == [{"seed": 3, "beta_g": 0.01}, {"seed": 3, "beta_g": 1.0}]
    for flag in (["--preset", "cpu"], ["--algo", "pearl"], ["--resume", str(swept_run)]):
        assert main(["--config", str(swept_run / "config.json"), "--out", str(tmp_path / "y"), *flag]) == 2
        assert "config" in capsys.readouterr().err


def test_print_config_resolves_preset_and_flags(capsys, monkeypatch):
    # the process's XLA_FLAGS are part of the record (read when the record is made; jax has started already)
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_graph_min_graph_size=1")
    assert main(["--env", "cheetah-vel", "--preset", "paper", "--set", "c_mi=0.05", "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["config"]["grad_steps_per_epoch"] == 2000 and printed["config"]["c_mi"] == 0.05
    assert printed["preset"] == "paper" and printed["runs"] == [{"seed": 0}]
    assert printed["xla_flags"] == "--xla_gpu_graph_min_graph_size=1"


def test_list_fields_documents_every_field_with_each_preset_and_its_kind(capsys):
    names = [f.name for f in dataclasses.fields(Config)]
    assert set(FIELD_DOCS) == set(names)
    assert main(["--list-fields", "--env", "cheetah-vel", "--algo", "pearl"]) == 0
    table = capsys.readouterr().out.splitlines()
    head = table[2]
    assert head == "| field | kind | paper | cpu | tiny | meaning |"
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in table[4:]}
    assert list(rows) == names
    assert rows["grad_steps_per_epoch"][1:4] == ["2000", "100", "5"]
    assert rows["c_mi"][0] == "traced, unused by pearl" and rows["beta_g"][1] == "0.1"  # PEARL's KL weight
    assert all(rows[n][0].startswith("traced") == (n in TRACED_FIELDS) for n in names)


def test_help_lists_the_choices_of_env_algo_and_preset():
    proc = subprocess.run([sys.executable, "-m", "experiments.train", "--help"], cwd=ROOT, capture_output=True,
                          text=True, env=dict(os.environ, PYTHONPATH=ROOT, COLUMNS="200"))
    assert proc.returncode == 0
    for choice in ("cheetah-vel", "point-robot-oracle", "globex, pearl", "paper, cpu, tiny", "--list-fields"):
        assert choice in proc.stdout, choice
    usage = proc.stdout.split("\n\n")[0]
    assert usage.startswith("usage: python -m experiments.train [-h]") and "\\" not in usage


def test_a_tied_sweep_gives_its_fields_one_value_per_run_crossed_with_the_rest(tmp_path, capsys):
    from globex_jax.run import make_specs, parse_sweep

    sweep = parse_sweep(["beta_g,beta_l=0.01,4", "c_mi=0,0.1"])
    assert sweep == {"beta_g,beta_l": [0.01, 4.0], "c_mi": [0.0, 0.1]}
    specs = make_specs([7], sweep)
    assert [dict(s.swept) for s in specs] == [
        {"beta_g": 0.01, "beta_l": 0.01, "c_mi": 0.0}, {"beta_g": 0.01, "beta_l": 0.01, "c_mi": 0.1},
        {"beta_g": 4.0, "beta_l": 4.0, "c_mi": 0.0}, {"beta_g": 4.0, "beta_l": 4.0, "c_mi": 0.1}]
    assert main([*TINY, "--sweep", "beta_g,beta_l=0.01,4", "--seeds", "1,2", "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["sweep"] == {"beta_g,beta_l": [0.01, 4.0]} and len(printed["runs"]) == 4


def test_progress_shows_mean_and_range_over_runs():
    assert progress_returns([-12.345]) == "-12.35"
    assert progress_returns([-10.0, -14.0, -12.0]) == "mean -12.00 [-14.00, -10.00]"


def _spawn(args):
    env = dict(os.environ, PYTHONPATH=ROOT, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "experiments.train", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # several training processes on one directory: about 40 s on a 2-core CPU
def test_one_run_directory_has_one_writer_and_a_dead_writer_s_lock_is_taken_over(tmp_path):
    out = tmp_path / "run"
    # A long run (many short epochs, a checkpoint every 5), so that it is still going while the others start.
    first = _spawn([*TINY, "--epochs", "2000", "--set", "grad_steps_per_epoch=200", "--set", "checkpoint_every=5",
                    "--out", str(out)])
    t0 = time.monotonic()
    while not (out / "checkpoints" / "5").is_dir():
        assert first.poll() is None, first.communicate()[1][-2000:]
        assert time.monotonic() - t0 < 600
        time.sleep(0.05)
    assert (out / ".lock").read_text().strip() == str(first.pid)
    for args in (["--resume", str(out)], [*TINY, "--out", str(out), "--overwrite"]):
        second = subprocess.run([sys.executable, "-m", "experiments.train", *args, "--quiet"], cwd=ROOT,
                                env=dict(os.environ, PYTHONPATH=ROOT), capture_output=True, text=True, timeout=600)
        err = second.stderr.strip()
        assert second.returncode == 2 and len(err.splitlines()) == 1, err
        assert f"is in use by another run (PID {first.pid}" in err
        assert first.poll() is None  # the running process is unharmed
    os.kill(first.pid, signal.SIGKILL)
    first.communicate(timeout=60)
    # The dead process's lock file remains, with its PID; the next run takes the lock over.
    assert (out / ".lock").read_text().strip() == str(first.pid)
    latest = max(int(n) for n in os.listdir(out / "checkpoints") if n.isdigit())
    third = subprocess.run([sys.executable, "-m", "experiments.train", "--resume", str(out), "--stop-after",
                            str(latest + 1), "--quiet"], cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT),
                           capture_output=True, text=True, timeout=600)
    assert third.returncode == 0, third.stderr[-2000:]
    assert f"resumed {out} from epoch {latest} of 2000" in third.stderr
    assert max(r["epoch"] for r in run_rows(out)) == latest + 1
