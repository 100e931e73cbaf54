"""experiments.benchmark: both shipped suites validate without compiling, a bad suite is one line and exit 2, and
the run / skip / resume / restart decisions on prepared directories, with one real tiny run and one real resume."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from experiments import benchmark
from globex_jax.config import make_config

SUITES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "suites")
PAPER_ENVS = ("point-robot", "sparse-point-robot", "cheetah-vel", "cheetah-dir", "ant-dir", "humanoid-dir",
              "hopper-rand-params", "walker-rand-params")


def test_the_quick_suite_validates_and_fits_its_half_hour():
    suite = benchmark.load_suite(os.path.join(SUITES, "quick.toml"))
    assert {(g.env, g.algo) for g in suite.groups} == {(e, a) for e in ("point-robot", "sparse-point-robot")
                                                      for a in ("globex", "pearl")}
    for g in suite.groups:
        assert (g.preset, g.seeds, g.config["epochs"], g.config["eval_every"]) == ("cpu", [0, 1, 2], 16, 1)
        # Only the named schedule departs from the cpu preset.
        expect = make_config(g.env, g.algo, "cpu", dict(epochs=16, eval_every=1, checkpoint_every=4)).to_dict()
        assert g.config == expect
    # Measured alone on the 2-core CPU (BENCHMARKS.md 4.4): about 20 s an epoch for a group's three seeds, and
    # about a minute of process start, init and compile per group.
    estimate = sum(20.0 / 3 * len(g.seeds) * g.config["epochs"] + 60 for g in suite.groups)
    assert estimate < 30 * 60


def test_the_paper_suite_validates_every_group():
    suite = benchmark.load_suite(os.path.join(SUITES, "paper.toml"))
    by_name = {g.name: g for g in suite.groups}
    for env in PAPER_ENVS:
        for algo in ("globex", "pearl"):
            g = by_name[f"{env}-{algo}"]
            assert (g.env, g.algo, g.preset, g.seeds, g.sweep) == (env, algo, "paper", [0, 1, 2, 3, 4], {})
            assert g.config == make_config(env, algo, "paper").to_dict()  # the SPEC section 6 schedule
    main = by_name["point-robot-globex"].config
    ablations = {name: g for name, g in by_name.items() if name.startswith("point-robot-globex-")}
    departures = {name: {k: v for k, v in g.config.items() if main[k] != v} for name, g in ablations.items()}
    assert departures == {
        "point-robot-globex-c_mi": {},
        "point-robot-globex-local_prior-normal": {"local_prior": "normal"},
        "point-robot-globex-global-mean": {"sample_global_embedding": False},
        "point-robot-globex-local-mean": {"sample_local_embedding": False},
        "point-robot-globex-both-mean": {"sample_global_embedding": False, "sample_local_embedding": False},
        "point-robot-globex-local_encoder-gru": {"local_encoder": "gru"},
    }
    assert ablations["point-robot-globex-c_mi"].sweep == {"c_mi": [0.0, 0.05, 0.2]}
    assert benchmark.vary_fields(suite) == ["local_encoder", "local_prior", "sample_global_embedding",
                                            "sample_local_embedding"]
    # MetaCURE's sparse half-cheetah (Fig. 6): the four algorithms at cheetah-vel-sparse's paper preset (MetaCURE's
    # config), 3 seeds, shortened to 150 epochs evaluated every other one.
    for algo in ("metacure", "globex-metacure", "globex", "pearl"):
        g = by_name[f"cheetah-vel-sparse-{algo}"]
        assert (g.env, g.algo, g.preset, g.seeds, g.sweep) == ("cheetah-vel-sparse", algo, "paper", [0, 1, 2], {})
        assert g.config == make_config("cheetah-vel-sparse", algo, "paper",
                                       dict(epochs=150, eval_every=2)).to_dict()
    # MetaWorld (Fig. 6 and the MetaWorld issue's reach comparison): MetaCURE's metaworld config, 3 seeds, 100 epochs
    metaworld = [("reach", "globex"), ("reach", "pearl")] + [
        (env, algo) for env in ("reach-sparse", "reach-wall-sparse") for algo in ("metacure", "globex-metacure")]
    for env, algo in metaworld:
        g = by_name[f"{env}-{algo}"]
        assert (g.env, g.algo, g.preset, g.seeds, g.sweep) == (env, algo, "paper", [0, 1, 2], {})
        assert g.config == make_config(env, algo, "paper", dict(epochs=100, eval_every=2)).to_dict()


def test_the_cpu_ablation_suite_is_the_paper_suites_point_robot_ablations_at_the_quick_schedule():
    suite = benchmark.load_suite(os.path.join(SUITES, "ablations.toml"))
    paper = {g.name: g for g in benchmark.load_suite(os.path.join(SUITES, "paper.toml")).groups}
    short = dict(epochs=16, eval_every=1, checkpoint_every=4)
    main = make_config("point-robot", "globex", "paper").to_dict()
    assert [g.name for g in suite.groups][0] == "point-robot-globex"
    assert {g.name for g in suite.groups} == {n for n in paper if n.startswith("point-robot-globex")}
    for g in suite.groups:
        p = paper[g.name]
        assert (g.env, g.algo, g.preset, g.seeds, g.sweep) == ("point-robot", "globex", "cpu", [0, 1, 2], p.sweep)
        departures = {k: v for k, v in p.config.items() if main[k] != v}
        assert g.config == make_config("point-robot", "globex", "cpu", {**short, **departures}).to_dict()
    assert benchmark.vary_fields(suite) == ["local_encoder", "local_prior", "sample_global_embedding",
                                            "sample_local_embedding"]


GOOD_GROUP = 'name = "g"\nenv = "point-robot"\nalgo = "pearl"\npreset = "tiny"\nseeds = [0]\n'


@pytest.mark.parametrize("text, message", [
    ('runs_dir = "r"\nout = "o"\nbogus = 1\n[[group]]\n' + GOOD_GROUP, "suite: unknown key(s) bogus"),
    ('runs_dir = "r"\n[[group]]\n' + GOOD_GROUP, 'suite: '),
    ('runs_dir = "r"\nout = "o"\n', "suite: "),
    ('runs_dir = "r"\nout = "o"\nschedules = 3\n[[group]]\n' + GOOD_GROUP, "suite: "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + "overrides = 3\n", "group g: overrides must be a table"),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + "sweep = { gamma = [0.9, 0.9] }\n",
     "group g: sweep: gamma repeats"),
    ('runs_dir = "r"\nout = "o"\n[[group]\n', "suite: "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP.replace("point-robot", "moon"), "group g: env: "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP.replace("pearl", "maml"), "group g: algo: "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + "overrides = { no_such = 1 }\n",
     "group g: unknown config field 'no_such'"),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + "overrides = { meta_batch = 0 }\n",
     "group g: meta_batch: "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + 'overrides = { algo = "globex" }\n', "group g: algo: "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + "sweep = { batch_size = [8, 16] }\n",
     "group g: sweep: 'batch_size' cannot be swept"),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + "sweep = { gamma = [0.9, 1.5] }\n", "group g: gamma: "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + 'schedule = "long"\n', "group g: schedule 'long'"),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP.replace("[0]", "[0, 0]"), "group g: seeds "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP.replace('"g"', '"../g"'), "group ../g: name "),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + "colour = 1\n", "group g: unknown key(s) colour"),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + '[[group]]\n' + GOOD_GROUP,
     "suite: group name 'g' appears twice"),
    ('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP + '[[group]]\n' + GOOD_GROUP.replace('"g"', '"h"'),
     "suite: groups g and h both train seed 0"),
])
def test_a_bad_suite_is_one_line_and_exit_2(tmp_path, capsys, text, message):
    path = tmp_path / "suite.toml"
    path.write_text(text)
    assert benchmark.main([str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {message}"), err


def test_missing_suite_and_bad_flags_are_refused(tmp_path, capsys):
    assert benchmark.main([str(tmp_path / "none.toml")]) == 2
    assert capsys.readouterr().err.startswith("error: suite: ")
    path = tmp_path / "suite.toml"
    path.write_text('runs_dir = "r"\nout = "o"\n[[group]]\n' + GOOD_GROUP)
    for flags, message in ((["--seeds", "0,x"], "--seeds: "), (["--seeds", "3"], "seeds: 3 not among group g"),
                           (["--group", "nope"], "group: no group 'nope'")):
        assert benchmark.main([str(path), "--dry-run", *flags]) == 2
        assert capsys.readouterr().err.startswith(f"error: {message}")


def tiny_suite(tmp_path) -> str:
    """Two tiny groups; the tests' other tiny runs (test_report) compile the same program."""
    text = ['runs_dir = "{}"\nout = "{}"\n'.format(tmp_path / "runs", tmp_path / "results"),
            '[defaults]\npreset = "tiny"\nseeds = [0, 1]\nenv = "point-robot"\nschedule = "s"\n',
            '[schedules.s]\nepochs = 12\ngrad_steps_per_epoch = 2\n',
            '[[group]]\nname = "pr-pearl"\nalgo = "pearl"\n', '[[group]]\nname = "pr-globex"\nalgo = "globex"\n']
    path = tmp_path / "suite.toml"
    path.write_text("".join(text))
    return str(path)


def plan_lines(capsys, suite: str, *flags) -> dict[str, str]:
    assert benchmark.main([suite, "--dry-run", *flags]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1].startswith("then: python -m experiments.report ")
    return {line.split(":")[0]: line.split(":", 1)[1].strip() for line in lines[:-1]}


def test_run_skip_resume_and_restart(tmp_path, capsys):
    suite = tiny_suite(tmp_path)
    runs = tmp_path / "runs"
    first = plan_lines(capsys, suite)
    assert first["pr-pearl"].startswith(f"run {runs}/pr-pearl: python -m experiments.train --env point-robot "
                                        f"--algo pearl --preset tiny --seeds 0,1 --out {runs}/pr-pearl --set epochs=12")
    assert first["pr-globex"].startswith(f"run {runs}/pr-globex")
    # One real group: train in a subprocess, then the report of what is finished.
    assert benchmark.main([suite, "--group", "pr-pearl"]) == 0
    assert "wrote " in capsys.readouterr().out
    table = (tmp_path / "results" / "table.md").read_text()
    assert "| pearl | 2 (0 1) | 12 |" in table
    assert benchmark.is_done(str(runs / "pr-pearl"))
    plan = plan_lines(capsys, suite)
    assert plan["pr-pearl"] == f"skip {runs}/pr-pearl" and plan["pr-globex"].startswith("run ")
    # A chunk of seeds goes to a directory of its own.
    assert plan_lines(capsys, suite, "--seeds", "1")["pr-pearl"].startswith(
        f"run {runs}/pr-pearl-seeds-1: python -m experiments.train --env point-robot --algo pearl --preset tiny "
        f"--seeds 1 --out {runs}/pr-pearl-seeds-1")
    # Prepared chunk directories: checkpoints but no summary -> resume; no checkpoint either -> restart.
    chunk = runs / "pr-pearl-seeds-0-1"
    shutil.copytree(runs / "pr-pearl", chunk)
    os.remove(chunk / "summary.json")
    plan = plan_lines(capsys, suite, "--seeds", "0,1", "--group", "pr-pearl")
    assert plan == {"pr-pearl": f"resume {chunk}: python -m experiments.train --resume {chunk}"}
    moved = tmp_path / "checkpoints-aside"
    shutil.move(chunk / "checkpoints", moved)
    plan = plan_lines(capsys, suite, "--seeds", "0,1", "--group", "pr-pearl")
    assert plan["pr-pearl"].startswith(f"restart {chunk}: python -m experiments.train ") and plan[
        "pr-pearl"].endswith(" --overwrite")
    shutil.move(moved, chunk / "checkpoints")
    # A resume for real: the whole group's directory set aside, so that the report does not see seeds 0 and 1
    # twice; the resumed run is at its last epoch, so it writes its summary and the report follows.
    shutil.move(runs / "pr-pearl", tmp_path / "whole-aside")
    assert benchmark.main([suite, "--seeds", "0,1", "--group", "pr-pearl"]) == 0
    assert benchmark.is_done(str(chunk))
    assert benchmark.report_dirs(benchmark.load_suite(suite), str(runs)) == [str(chunk)]
    table = (tmp_path / "results" / "table.md").read_text()
    assert "| pearl | 2 (0 1) | 12 |" in table and str(chunk) in table


def test_a_directory_made_by_another_config_is_refused(tmp_path, capsys):
    suite = tiny_suite(tmp_path)
    d = tmp_path / "runs" / "pr-pearl"
    os.makedirs(d)
    record = {"config": dict(benchmark.load_suite(suite).groups[0].config, grad_steps_per_epoch=3),
              "runs": [{"seed": 0}, {"seed": 1}]}
    (d / "config.json").write_text(json.dumps(record))
    assert benchmark.main([suite, "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: grad_steps_per_epoch: {d} was made with grad_steps_per_epoch=3") and len(
        err.splitlines()) == 1
    record["config"]["grad_steps_per_epoch"] = 2
    record["runs"] = [{"seed": 0}]
    (d / "config.json").write_text(json.dumps(record))
    assert benchmark.main([suite, "--dry-run"]) == 2
    assert capsys.readouterr().err.startswith(f"error: seeds: {d} holds the runs")


def test_a_field_added_after_the_run_counts_only_where_the_algorithm_reads_it(tmp_path, capsys):
    """A directory made before a field existed: a field that pearl never reads (local_encoder) is not held against
    it; one it reads (eval_belief) still is."""
    suite = tiny_suite(tmp_path)
    d = tmp_path / "runs" / "pr-pearl"
    os.makedirs(d)
    config = dict(benchmark.load_suite(suite).groups[0].config)
    del config["local_encoder"]
    record = {"config": config, "runs": [{"seed": 0}, {"seed": 1}]}
    (d / "config.json").write_text(json.dumps(record))
    assert benchmark.main([suite, "--dry-run"]) == 0
    assert capsys.readouterr().out.startswith(f"pr-pearl: restart {d}")
    del config["eval_belief"]
    (d / "config.json").write_text(json.dumps(record))
    assert benchmark.main([suite, "--dry-run"]) == 2
    assert capsys.readouterr().err.startswith(f"error: eval_belief: {d} was made with eval_belief=None")
