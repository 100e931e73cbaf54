"""The MetaCURE family's compiled epoch: seeds vmapped, determinism, the CLI on the point robots (with a stop and
a resume), cheetah-vel-sparse; and its presets and validation."""

import json
import math
import os
import re

import numpy as np
import pytest

from envs.registry import make_env
from experiments.train import main
from globex_jax.config import ConfigError, make_config, validate
from globex_jax.run import Experiment, make_specs
from tests.conftest import (run_epochs, runs_at_eval_every, start_worker, stop_workers, tiny_config,
                            worker_results)

ALGOS = ("metacure", "globex-metacure")
KEYS = {"epoch", "seed", "env_steps", "grad_steps", "wall_s", "adapt_return", "adapt_return_std", "explore_return",
        "evictions", "all_episode_return", "r_int"}


def _expected_env_steps(cfg, env, epochs):
    H = env.episode_length
    slot = lambda n: math.ceil(n / H)  # noqa: E731
    E, X, X0 = cfg.exploration_episodes, 2 * cfg.explore_meta_episodes, cfg.explore_init_meta_episodes
    initial = cfg.num_train_tasks * (X0 * E + slot(cfg.initial_steps)) * H
    per_epoch = cfg.tasks_per_epoch * (X * E + slot(cfg.prior_steps) + slot(cfg.posterior_steps)
                                       + slot(cfg.extra_rl_steps)) * H
    return initial + epochs * per_epoch


@pytest.mark.slow  # five compiled programs each: over a minute on a 2-core CPU (make test-slow)
@pytest.mark.parametrize("algo", ALGOS)
def test_epoch_compiles_once_seeds_vmapped_match_solo_and_repeat_exactly(algo):
    cfg, env = tiny_config(algo=algo)
    exp = Experiment(cfg, make_specs([0, 1], {}), env)
    rows = run_epochs(exp, 2)
    assert exp.trace_count == 1 and len(rows) == 4
    for r in rows:
        assert KEYS | {f"loss/{n}" for n in exp.trainer.loss_names()} <= set(r)
        assert r["env_steps"] == _expected_env_steps(cfg, env, r["epoch"]) and r["evictions"] == 0
        assert all(math.isfinite(v) for v in r.values() if isinstance(v, float))
    assert rows[0]["adapt_return"] != rows[1]["adapt_return"], "the seeds differ"
    assert run_epochs(Experiment(cfg, make_specs([0, 1], {}), env), 2) == rows, "same seeds, same metrics"
    solo = run_epochs(Experiment(cfg, make_specs([1], {}), env), 2)
    for ref, row in zip(solo, [r for r in rows if r["seed"] == 1]):
        for k, v in ref.items():
            if isinstance(v, float):
                np.testing.assert_allclose(row[k], v, rtol=1e-4, atol=1e-5, err_msg=k)
            else:
                assert row[k] == v, k


@pytest.mark.slow  # two CLI runs of a compiled MetaCURE program each: about 40 s on a 2-core CPU
@pytest.mark.parametrize("algo", ALGOS)
def test_cli_trains_on_the_point_robot_and_resumes(algo, tmp_path):
    out = tmp_path / algo
    args = ["--env", "point-robot", "--algo", algo, "--preset", "tiny", "--seeds", "1", "--epochs", "2", "--quiet"]
    assert main([*args, "--out", str(out), "--stop-after", "1"]) == 0
    assert main(["--resume", str(out), "--quiet"]) == 0
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert [r["epoch"] for r in rows] == [1, 2] and KEYS <= set(rows[-1])
    summary = json.load(open(out / "summary.json"))
    assert summary["algo"] == algo and summary["runs"][0]["final_adapt_return"] == rows[-1]["adapt_return"]
    assert os.path.getsize(out / "trajectories.png") > 0


@pytest.mark.slow  # two MJX cheetah programs: minutes on a 2-core CPU (make test-slow)
def test_cheetah_vel_sparse_trains_one_epoch_with_both():
    """MetaCURE's task (SPEC section 5, H = 64) through both algorithms: one tiny epoch each, one exploration
    episode as in MetaCURE's config, in a worker whose MJX compiles run at a lower LLVM optimisation level."""
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "metacure_worker.py")
    proc = start_worker(script, ["cheetah-vel-sparse", *ALGOS], "--xla_backend_optimization_level=0")
    try:
        results = worker_results(proc, timeout=3600)
    finally:
        stop_workers([proc])
    for algo in ALGOS:
        assert "error" not in results[algo], results[algo].get("error")
        row = results[algo]["row"]
        assert row["env_steps"] == results[algo]["expected_env_steps"], algo
        assert KEYS <= set(row) and all(math.isfinite(v) for v in row.values() if isinstance(v, float)), algo


def test_cheetah_vel_sparse_paper_preset_is_metacures_for_every_algorithm():
    """SPEC_METACURE section 7's cheetah column: for GLOBEX and PEARL MetaCURE's extra RL posterior steps are
    their posterior_steps (RL buffer only)."""
    common = dict(epochs=5000, num_train_tasks=100, num_test_tasks=30, latent_dim=2, meta_batch=16, batch_size=64,
                  context_batch=64, grad_steps_per_epoch=1000, tasks_per_epoch=5, initial_steps=256,
                  prior_steps=256, exploration_episodes=1, reward_scale=10.0, gamma=0.99, tau=0.005,
                  lr_encoder=3e-4, lr_q=3e-4, lr_v=3e-4, lr_policy=3e-4)
    family = dict(posterior_steps=0, extra_rl_steps=256, explore_meta_episodes=2, explore_init_meta_episodes=3,
                  belief_every=1, belief_every_eval=1, kl_lambda=1e-3, intrinsic_weight=0.2, rl_hidden=(300,) * 3,
                  consider_dynamics=False, oracle="per_task", lr_policy_e=3e-4, lr_decoder=3e-4, lr_oracle=3e-4)
    want = dict(globex=dict(common, posterior_steps=256, beta_g=0.01, beta_l=0.01, c_trans=1.0, c_mi=0.1),
                pearl=dict(common, posterior_steps=256, beta_g=0.1),
                metacure=dict(common, **family, encoder="snail", encoder_hidden=(64, 64, 64)),
                **{"globex-metacure": dict(common, **family, beta_g=0.01, beta_l=0.01, c_trans=1.0, c_mi=0.1,
                                           encoder_hidden=(200, 200, 200))})
    env = make_env("cheetah-vel-sparse")
    for algo, fields in want.items():
        cfg = make_config("cheetah-vel-sparse", algo, "paper", episode_length=64)
        assert {k: getattr(cfg, k) for k in fields} == fields, algo
        validate(cfg, env)


@pytest.mark.parametrize("env_name", ["point-robot", "point-robot-xy", "sparse-point-robot", "point-robot-oracle"])
@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("preset", ["paper", "cpu", "tiny"])
def test_point_robot_presets_validate(env_name, algo, preset):
    env = make_env(env_name)
    cfg = make_config(env_name, algo, preset, episode_length=env.episode_length)
    validate(cfg, env)
    assert cfg.batch_size == cfg.context_batch


@pytest.mark.parametrize("overrides,field", [
    (dict(batch_size=16), "batch_size"),
    (dict(eval_belief="chain"), "eval_belief"),
    (dict(encoder="gru"), "encoder"),
    (dict(oracle="shared"), "oracle"),
    (dict(extra_rl_steps=-1), "extra_rl_steps"),
    (dict(explore_meta_episodes=0), "explore_meta_episodes"),
    (dict(lr_policy_e=0.0), "lr_policy_e"),
    (dict(debug_nan_loss="transition"), "debug_nan_loss"),
])
def test_bad_metacure_configs_name_the_field(overrides, field):
    cfg, env = tiny_config(algo="metacure", **overrides)
    with pytest.raises(ConfigError, match=f"^{field}:"):
        validate(cfg, env)


def test_validation_of_the_family_against_the_core():
    env = make_env("point-robot")
    cfg = make_config("point-robot", "metacure", "tiny", dict(posterior_steps=0, initial_steps=0), episode_length=20)
    validate(cfg, env)  # MetaCURE's configs collect no initial pi steps (MetaWorld) or no posterior_steps
    with pytest.raises(ConfigError, match="^posterior_steps:"):
        validate(make_config("point-robot", "globex", "tiny", dict(posterior_steps=0), episode_length=20), env)
    ant = make_env("ant-dir")
    with pytest.raises(ConfigError, match="^env:.*can terminate"):
        validate(make_config("ant-dir", "metacure", "tiny", episode_length=ant.episode_length), ant)
    gm = make_config("point-robot", "globex-metacure", "tiny", dict(debug_nan_loss="club"), episode_length=20)
    validate(gm, env)


def test_list_fields_marks_the_fields_each_family_ignores(capsys):
    assert main(["--list-fields", "--env", "point-robot", "--algo", "metacure"]) == 0
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in capsys.readouterr().out.splitlines()[4:]}
    assert rows["kl_lambda"] == "traced" and rows["beta_g"] == "traced, unused by metacure"
    assert main(["--list-fields", "--env", "point-robot", "--algo", "globex"]) == 0
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in capsys.readouterr().out.splitlines()[4:]}
    assert rows["kl_lambda"] == "traced, unused by globex" and rows["encoder"] == "static, unused by globex"


@pytest.mark.slow  # MetaCURE's own program compiled for it: about 30 s; GLOBEX's NaN guard stays in the fast tier
def test_nan_guard_names_the_poisoned_exploration_loss():
    """The core's NaN guard over the family's own losses: a NaN in pi_e's critic loss at epoch 0 stops the run
    there, naming the loss."""
    from globex_jax.run import NonFiniteError

    cfg, env = tiny_config(algo="globex-metacure", debug_nan_epoch=0, debug_nan_loss="q_e")
    exp = Experiment(cfg, make_specs([0], {}), env)
    states, metrics = exp.epoch(exp.init_state(), 0)
    with pytest.raises(NonFiniteError, match=r"non-finite loss/q_e at epoch 1 \(gradient step 0 of that epoch\)"):
        exp.check_finite(metrics, 0)


@pytest.mark.slow  # two compiled MetaCURE programs: minutes on a 2-core CPU (make test-slow)
def test_metacure_skips_evaluation_between_evaluation_epochs_and_trains_the_same():
    """eval_every=2 for MetaCURE (Fig. 6's suite evaluates every other epoch): the evaluation runs on epochs 2 and
    3 (the last) of three, its summary (all_episode_return too) is zero on epoch 1, and the training is that of
    eval_every=1: the counters exactly, the losses, the evaluation epochs' summaries and the final state to float32
    reordering. (Unlike GLOBEX's case in tests/test_trainer.py, which is bit for bit, MetaCURE's losses were seen
    1 float32 ulp apart from epoch 1 on: the two programs are compiled apart, and XLA may order sums differently.)"""
    import jax

    from globex_jax.algos.metacure.passes import summary_keys

    runs = runs_at_eval_every("metacure", epochs=3)
    summary = summary_keys(make_env("point-robot"))
    (s1, m1), (s2, m2) = runs[1], runs[2]
    for e, (a, b) in enumerate(zip(m1, m2)):
        assert set(a) == set(b) and set(summary) <= set(a)
        evaluated = e in (1, 2)
        assert not evaluated or np.all(b["adapt_return"] != 0)
        for k in a:
            if k not in summary and np.issubdtype(np.asarray(a[k]).dtype, np.integer):
                np.testing.assert_array_equal(b[k], a[k], err_msg=f"epoch {e}: {k}")
            elif k not in summary:
                np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=f"epoch {e}: {k}")
            elif evaluated:
                np.testing.assert_allclose(b[k], a[k], rtol=1e-6, atol=1e-5, err_msg=f"epoch {e}: {k}")
            else:
                np.testing.assert_array_equal(b[k], np.zeros(2), err_msg=f"epoch {e}: {k}")
    # The key projection's bias of SNAIL's attention (Dense_1 of each AttentionBlock) shifts every logit of a
    # query by q . b, which the softmax ignores: its true gradient is zero, and Adam turns the float32 noise of
    # that gradient into steps of the learning rate's size. It is the one part of the state left unchecked.
    key_bias = re.compile(r"AttentionBlock_\d+'\]\['Dense_1'\]\['bias'\]")
    checked = 0
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(s1), jax.tree.leaves(s2)):
        name, x, y = jax.tree_util.keystr(path), np.asarray(x), np.asarray(y)
        if not np.issubdtype(x.dtype, np.inexact):
            np.testing.assert_array_equal(y, x, err_msg=name)
        elif not key_bias.search(name):
            np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-5, err_msg=name)
            checked += 1
    assert checked > 50
