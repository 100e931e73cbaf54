"""Runs that survive: exact resume, SIGTERM, kill -9 mid-checkpoint, bad checkpoints, the NaN guard.

Every training run here but the NaN one uses the one config RUN, so its programs compile once; the subprocesses
load them from the persistent compilation cache that tests/conftest.py sets up (its directory reaches them through
JAX_COMPILATION_CACHE_DIR in the environment).
"""

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from experiments.train import build_parser, main, setup
from globex_jax.checkpoint import CheckpointError, Checkpoints

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EPOCHS = 6
# Epochs of about a quarter second, so that a signal sent after the first one lands mid-run.
RUN = ["--preset", "tiny", "--seeds", "0,1", "--epochs", str(EPOCHS), "--set", "grad_steps_per_epoch=400",
       "--set", "checkpoint_every=2", "--set", "max_to_keep=2", "--quiet"]

# Runs the CLI with orbax's commit of epoch 4's checkpoint blocked: every file is written into the temporary
# directory, which is not yet renamed. It tells the test through the file $MARKER; the test then sends SIGKILL.
# This patches a private orbax module, so an orbax that moves it fails this test loudly (no marker appears).
HANG_IN_COMMIT = """
import os, sys, time
from orbax.checkpoint._src.path import atomicity

finalize = atomicity.AtomicRenameTemporaryPath.finalize

async def hang(self, *args, **kwargs):
    if self.get_final().name == "4":
        open(os.environ["MARKER"], "w").close()
        time.sleep(600)
    return await finalize(self, *args, **kwargs)

atomicity.AtomicRenameTemporaryPath.finalize = hang
from experiments.train import main
sys.exit(main(sys.argv[1:]))
"""


def rows(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def without_wall(rs):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]


def complete(out):
    return sorted(int(n) for n in os.listdir(os.path.join(out, "checkpoints")) if n.isdigit())


def final_digest(out):
    ckpt = Checkpoints(str(out), 2)
    try:
        return ckpt.meta(EPOCHS)["digest"]
    finally:
        ckpt.close()


def assert_same_run(out, straight):
    """Every metrics field but wall_s, and the whole final TrainState bit for bit (its digest)."""
    assert without_wall(rows(out)) == without_wall(rows(straight))
    assert final_digest(out) == final_digest(straight)
    with open(os.path.join(out, "metrics.csv")) as f:
        assert len(f.read().splitlines()) == 1 + len(rows(straight))


def spawn(args, code=None, **env):
    """A training process of its own, sharing this session's compilation cache."""
    cmd = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "experiments.train", *args]
    env = dict(os.environ, PYTHONPATH=ROOT, PYTHONUNBUFFERED="1", **env)
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(condition, proc, timeout=300.0):
    t0 = time.monotonic()
    while not condition():
        if proc.poll() is not None:
            pytest.fail(f"the training process exited with {proc.returncode} first: {proc.communicate()[1][-2000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("timed out waiting for the training process")
        time.sleep(0.005)


def record(exp):
    return dict(config=exp.cfg.to_dict(), runs=[s.as_dict() for s in exp.specs])


def resume(out, capsys, *extra):
    capsys.readouterr()
    code = main(["--resume", str(out), "--quiet", *extra])
    return code, capsys.readouterr().err.strip()


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight") / "run"
    assert main([*RUN, "--out", str(out)]) == 0
    return out


def test_straight_run_checkpoints_and_prunes(straight):
    assert complete(straight) == [4, 6]  # every 2 epochs and the last, max_to_keep=2
    assert [r["epoch"] for r in rows(straight)] == [e for e in range(1, EPOCHS + 1) for _ in (0, 1)]
    summary = json.load(open(straight / "summary.json"))
    assert summary["resumed_from_epoch"] is None and summary["epochs_run"] == EPOCHS


def test_compile_after_init_gives_the_same_run(straight, tmp_path):
    """The straight run compiled its epoch alongside init; the old order builds the same programs."""
    out = tmp_path / "run"
    assert main([*RUN, "--out", str(out), "--compile-after-init"]) == 0
    assert_same_run(out, straight)
    log = {str(d): [line.split(" ", 1)[1] for line in (d / "progress.log").read_text().splitlines()]
           for d in (out, straight)}
    assert log[str(out)][1].endswith("; compiling the epoch (read back from the compilation cache when this "
                                     "program ran before)")
    assert log[str(straight)][0].endswith(", with the epoch compiling alongside (read back from the compilation "
                                          "cache when this program ran before)")
    assert re.fullmatch(r"init took \d+\.\d s", log[str(straight)][1])
    assert re.search(r"; init and compile together \d+\.\d s$", log[str(straight)][2])
    summaries = [json.load(open(d / "summary.json")) for d in (out, straight)]
    for s in summaries:
        assert s["startup_s"] >= s["compile_s"] > 0 and s["startup_s"] >= s["init_s"] > 0


def test_stop_then_resume_equals_the_uninterrupted_run(straight, tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*RUN, "--out", str(out), "--stop-after", "3"]) == 0
    stopped_line, timing_line = capsys.readouterr().err.strip().splitlines()
    assert stopped_line == (f"stopped after epoch 3 of {EPOCHS} (--stop-after), checkpoint saved; "
                            f"resume with: python -m experiments.train --resume {out}")
    assert re.fullmatch(r"this process: init \d+\.\d s, compile \d+\.\d s, 3 epochs in \d+\.\d s", timing_line)
    assert complete(out) == [2, 3]
    code, err = resume(out, capsys)
    assert code == 0
    assert err == f"resumed {out} from epoch 3 of {EPOCHS} ({out / 'checkpoints' / '3'})"
    # --quiet keeps stderr to that line; the run directory's progress.log has every phase of both processes
    log = [line.split(" ", 1)[1] for line in (out / "progress.log").read_text().splitlines()]
    assert [line.split(" ")[0] for line in log] == ["init:", "init", "compiled", "resumed", "init", "compiled"]
    compiled = r"compiled in (\d+\.\d) s \(tracing and lowering (\d+\.\d) s, XLA \d+\.\d s\)"
    assert log[3] == f"resumed from epoch 3 of {EPOCHS}" and re.fullmatch(compiled, log[5])
    total, lowering = map(float, re.fullmatch(compiled, log[5]).groups())
    assert 0.0 < lowering <= total + 0.1
    summary = json.load(open(out / "summary.json"))
    assert summary["resumed_from_epoch"] == 3 and summary["epochs_run"] == EPOCHS - 3
    assert_same_run(out, straight)
    assert complete(out) == [4, 6]
    # A finished run resumes to nothing, and says so.
    code, err = resume(out, capsys)
    assert code == 0 and f"from epoch {EPOCHS} of {EPOCHS}" in err
    assert json.load(open(out / "summary.json"))["epochs_run"] == 0


def test_sigterm_finishes_the_epoch_saves_and_resumes_exactly(straight, tmp_path, capsys):
    out = tmp_path / "run"
    proc = spawn([*RUN, "--out", str(out)])
    jsonl = out / "metrics.jsonl"
    wait_for(lambda: jsonl.exists() and jsonl.read_text().count("\n") >= 2, proc)  # epoch 1, both seeds
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err
    stopped = complete(out)[-1]
    assert 1 <= stopped < EPOCHS, "the run ended before the signal arrived"
    stopped_line, timing_line = err.strip().splitlines()[-2:]
    assert stopped_line == (f"stopped after epoch {stopped} of {EPOCHS} (SIGTERM), checkpoint "
                            f"saved; resume with: python -m experiments.train --resume {out}")
    assert re.fullmatch(rf"this process: init \d+\.\d s, compile \d+\.\d s, {stopped} epochs in \d+\.\d s",
                        timing_line)
    assert max(r["epoch"] for r in rows(out)) == stopped
    code, err = resume(out, capsys)
    assert code == 0 and f"from epoch {stopped} of {EPOCHS}" in err
    assert_same_run(out, straight)


def test_kill9_while_writing_a_checkpoint_resumes_from_the_previous_one(straight, tmp_path, capsys):
    out, marker = tmp_path / "run", tmp_path / "in-commit"
    proc = spawn([*RUN, "--out", str(out)], code=HANG_IN_COMMIT, MARKER=str(marker))
    wait_for(marker.exists, proc)
    partial = [n for n in os.listdir(out / "checkpoints") if n.startswith("4.")]
    assert partial, "epoch 4's checkpoint should be in its temporary directory"
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert complete(out) == [2]  # the half-written one is not listed
    # Epoch 4 was logged before its save began; epochs after it may have run while the save hung.
    assert max(r["epoch"] for r in rows(out)) >= 4
    code, err = resume(out, capsys)
    assert code == 0 and f"from epoch 2 of {EPOCHS}" in err
    assert_same_run(out, straight)
    assert sorted(os.listdir(out / "checkpoints")) == ["4", "6"]  # the leftover is cleaned up


def _data_files(ckpt_dir):
    return [os.path.join(d, f) for d, _, fs in os.walk(ckpt_dir / "state") for f in fs if d.endswith(os.sep + "d")]


def _flip_a_data_byte(ckpt_dir):
    path = max(_data_files(ckpt_dir), key=os.path.getsize)
    data = bytearray(open(path, "rb").read())
    data[len(data) // 2] ^= 0x01
    open(path, "wb").write(bytes(data))


def _change_the_saved_digest(ckpt_dir):
    """Deterministic stand-in for bit rot that still decodes: the arrays no longer match the saved digest."""
    path = ckpt_dir / "meta" / "metadata"
    meta = json.loads(path.read_text())
    meta["digest"] = ("0" if meta["digest"][0] != "0" else "1") + meta["digest"][1:]
    path.write_text(json.dumps(meta))


def _truncate_the_data_files(ckpt_dir):
    for path in _data_files(ckpt_dir):
        os.truncate(path, os.path.getsize(path) // 2)


def _garble_array_metadata(ckpt_dir):
    (ckpt_dir / "state" / "_METADATA").write_text("{not json")


def _drop_the_record(ckpt_dir):
    shutil.rmtree(ckpt_dir / "meta")


# The array data are compressed and their order in the file varies between runs, so a flipped byte either
# breaks decompression ("could not be read") or decodes to other values (caught by the digest): both are
# clean refusals. The digest path itself is pinned down by "changed-digest".
_EITHER = ("is corrupt: its arrays do not match the digest saved with them", "could not be read")


@pytest.mark.parametrize("damage,expect", [
    (_flip_a_data_byte, _EITHER),
    (_change_the_saved_digest, ("is corrupt: its arrays do not match the digest saved with them",)),
    (_truncate_the_data_files, ("could not be read (ValueError: OUT_OF_RANGE",)),
    (_garble_array_metadata, ("could not be read",)),
    (_drop_the_record, ("could not be read",)),
], ids=["flipped-byte", "changed-digest", "truncated-files", "garbled-metadata", "missing-record"])
def test_a_corrupt_checkpoint_is_refused_clearly_and_nothing_is_lost(straight, tmp_path, capsys, damage, expect):
    out = tmp_path / "run"
    shutil.copytree(straight, out)
    damage(out / "checkpoints" / str(EPOCHS))
    before = (out / "metrics.jsonl").read_text()
    code, err = resume(out, capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith(f"error: checkpoint: {out / 'checkpoints' / str(EPOCHS)} ")
    assert any(e in err for e in expect), err
    assert err.endswith(f"delete {out / 'checkpoints' / str(EPOCHS)} to resume from epoch 4")
    assert (out / "metrics.jsonl").read_text() == before and complete(out) == [4, 6]


@pytest.mark.parametrize("field,value,expect", [
    ("env", "sparse-point-robot", "env 'point-robot' there, 'sparse-point-robot' here"),
    ("rl_hidden", [32, 32], "rl_hidden [16, 16] there, [32, 32] here"),
])
def test_a_checkpoint_of_another_config_is_refused_naming_the_field(straight, tmp_path, capsys, field, value,
                                                                    expect):
    out = tmp_path / "run"
    shutil.copytree(straight, out)
    saved = json.load(open(out / "config.json"))
    saved["config"][field] = value
    json.dump(saved, open(out / "config.json", "w"))
    code, err = resume(out, capsys)
    assert code == 2 and len(err.splitlines()) == 1
    assert "was written by a different config" in err and expect in err


def _drop_from_both_records(out, field):
    """As if the run had been written before `field` existed: neither its config.json nor its checkpoints'
    records name it."""
    saved = json.load(open(out / "config.json"))
    del saved["config"][field]
    json.dump(saved, open(out / "config.json", "w"))
    for epoch in complete(out):
        path = out / "checkpoints" / str(epoch) / "meta" / "metadata"
        meta = json.loads(path.read_text())
        del meta["config"][field]
        path.write_text(json.dumps(meta))


def test_a_checkpoint_written_before_a_field_existed_resumes_with_its_default(straight, tmp_path, capsys):
    """A field the records lack counts as its default (the behaviour before it existed): the run resumes. Where
    this process's value is not the default (set on the command line of a fresh run, say), it is refused."""
    from globex_jax.checkpoint import _config_differences

    out = tmp_path / "run"
    shutil.copytree(straight, out)
    _drop_from_both_records(out, "paired_critics")  # RUN leaves it at its default, False
    code, err = resume(out, capsys)
    assert code == 0, err
    assert f"from epoch {EPOCHS} of {EPOCHS}" in err
    meta = json.loads((out / "checkpoints" / str(EPOCHS) / "meta" / "metadata").read_text())
    here = dict(meta["config"], paired_critics=True)
    assert _config_differences(dict(config=here, runs=meta["runs"]), meta) == ["paired_critics False there, True here"]
    assert _config_differences(dict(config=dict(here, paired_critics=False), runs=meta["runs"]), meta) == []


def test_stored_arrays_unlike_the_config_s_are_refused_not_cast(straight):
    """Orbax would cast a stored int32 into a requested float32; a changed TrainState must not load silently."""
    exp, _, _ = setup(build_parser().parse_args(["--resume", str(straight)]))
    want = exp.abstract_state()
    other = want.replace(env_steps=jax.ShapeDtypeStruct(want.env_steps.shape, np.float32,
                                                        sharding=want.env_steps.sharding))
    ckpt = Checkpoints(str(straight), 2)
    try:
        with pytest.raises(CheckpointError, match=r"holds env_steps as int32\[2\], this config builds float32\[2\]"):
            ckpt.restore_latest(lambda: other, record(exp))
    finally:
        ckpt.close()


@pytest.mark.parametrize("staging", ["host", "device", "auto"])
def test_a_save_keeps_its_own_copy_and_reports_a_failed_write(tmp_path, staging):
    """save() returns before the write; deleting the device arrays then (as a donating epoch does) changes
    nothing in the checkpoint, and a write that fails raises at the next wait, not never."""
    import jax.numpy as jnp

    states = dict(w=jnp.arange(6.0).reshape(2, 3), n=jnp.array([3, 4], jnp.int32))
    want = jax.device_get(jax.tree.map(jnp.copy, states))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), states)
    ckpt = Checkpoints(str(tmp_path / "run"), 2, staging)
    try:
        ckpt.save(1, states, dict(config={}, runs=[], wall_s=1.0))
        # auto stages on the host on the CPU backend
        assert ckpt.last_staging == ("host" if staging == "auto" else staging)
        for x in jax.tree.leaves(states):
            x.delete()
        got, meta = ckpt.restore_latest(lambda: abstract, dict(config={}, runs=[]))
        assert meta["epoch"] == 1 and ckpt.epochs() == [1]
        assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(a, np.asarray(b)), want, got))
        ckpt.save(2, got, dict(config={}, runs=[], wall_s=object()))  # not JSON: fails on the writer thread
        with pytest.raises(TypeError, match="not JSON serializable"):
            ckpt.wait()
        assert ckpt.epochs() == [1]
    finally:
        ckpt.close()


def test_the_digest_is_sha256_of_every_leaf_s_c_order_bytes():
    """Written without a tobytes() copy, the digest must stay the one older checkpoints saved."""
    import hashlib

    import jax.numpy as jnp
    import ml_dtypes

    from globex_jax.checkpoint import state_digest

    leaves = [np.arange(12, dtype=np.float32).reshape(3, 4).T,  # not C-contiguous
              np.array([True, False, True]), np.arange(5).astype(ml_dtypes.bfloat16), np.int32(7),
              np.zeros((0, 3), np.float32), jnp.arange(4, dtype=jnp.int32)]
    want = hashlib.sha256()
    for leaf in leaves:
        want.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    assert state_digest(dict(enumerate(leaves))) == want.hexdigest()
    # and it sees a change of one element
    other = list(leaves)
    other[2] = other[2].copy()
    other[2][4] = 0
    assert state_digest(dict(enumerate(other))) != want.hexdigest()


def test_staging_is_chosen_by_the_backend_and_the_device_memory_left():
    from globex_jax.checkpoint import choose_staging

    gib = 2**30
    fits = dict(bytes_limit=80 * gib, bytes_in_use=10 * gib, peak_bytes_in_use=20 * gib)
    assert choose_staging("auto", "gpu", [fits, fits], 5 * gib) == "device"
    assert choose_staging("auto", "gpu", [fits, dict(fits, peak_bytes_in_use=70 * gib)], 5 * gib) == "host"
    assert choose_staging("auto", "gpu", [fits], 53 * gib) == "host"  # 20 + 53 > 72 = 90% of 80
    assert choose_staging("auto", "gpu", [None], gib) == "host"  # no memory figures: the safe way
    assert choose_staging("auto", "gpu", [{}], gib) == "host"
    assert choose_staging("auto", "cpu", [fits], gib) == "host"
    assert choose_staging("device", "cpu", [], gib) == "device" and choose_staging("host", "gpu", [fits], 0) == "host"
    with pytest.raises(ValueError, match="checkpoint staging: one of auto, host, device, got 'disk'"):
        choose_staging("disk", "gpu", [fits], 0)
    with pytest.raises(ValueError, match="got 'disk'"):
        Checkpoints("/nonexistent/never-made", 2, "disk")


@pytest.mark.slow  # a third run of the schedule: about 20 s; host staging's stop and resume stay in the fast tier
def test_device_staging_stops_and_resumes_to_the_straight_run(straight, tmp_path, capsys):
    """The checkpoints staged through a device copy restore to the same run, bit for bit."""
    out = tmp_path / "run"
    assert main([*RUN, "--out", str(out), "--stop-after", "3", "--checkpoint-staging", "device"]) == 0
    assert complete(out) == [2, 3]
    code, _ = resume(out, capsys, "--checkpoint-staging", "device")
    assert code == 0
    assert_same_run(out, straight)


def test_no_checkpoint_yet_is_a_clear_error(straight, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(straight / "config.json", out / "config.json")
    code, err = resume(out, capsys)
    assert code == 2 and "no complete checkpoint" in err and "--overwrite" in err


def test_injected_nan_stops_naming_the_loss_and_the_last_good_checkpoint_loads(tmp_path, capsys):
    out = tmp_path / "run"
    # test_cli's tiny PEARL run (so the init program is shared), poisoned in its 2nd epoch (debug_nan_epoch is 0-based).
    code = main(["--algo", "pearl", "--preset", "tiny", "--seeds", "0", "--epochs", "2", "--set",
                 "grad_steps_per_epoch=3", "--set", "checkpoint_every=1", "--set", "debug_nan_epoch=1",
                 "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 3 and len(err.splitlines()) == 1
    assert err.startswith("error: non-finite loss/q at epoch 2 (gradient step 0 of that epoch), run seed 0; ")
    assert err.endswith(f"the last good checkpoint is epoch 1 ({out / 'checkpoints' / '1'})")
    assert [r["epoch"] for r in rows(out)] == [1]  # nothing of the bad epoch is logged or saved
    assert complete(out) == [1]
    exp, _, _ = setup(build_parser().parse_args(["--resume", str(out)]))
    ckpt = Checkpoints(str(out), exp.cfg.max_to_keep)
    try:
        states, meta = ckpt.restore_latest(exp.abstract_state, record(exp))
    finally:
        ckpt.close()
    assert meta["epoch"] == 1 and math.isfinite(meta["wall_s"])
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(jax.device_get(states.params)))
    assert int(states.grad_steps[0]) == 3
