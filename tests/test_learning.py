"""Learning: GLOBEX on the point robot improves its adaptation return, seed fixed.

For scale: going straight to the goal scores about -4.5, staying at the origin -20,
and the untrained policy about -25.
"""

import pytest

from globex_jax.config import make_config
from globex_jax.run import Experiment, make_specs

pytestmark = pytest.mark.slow  # 50 epochs of training (make test-slow)

# A small config that trains in a few minutes on a 2-core CPU.
LEARN = dict(
    reward_scale=5.0,
    rl_hidden=(64, 64),
    encoder_hidden=(32, 32),
    decoder_hidden=(32, 32),
    meta_batch=4,
    batch_size=64,
    context_batch=32,
    grad_steps_per_epoch=500,
    epochs=50,
    eval_every=1,
    beta_g=0.01,  # the weight these gates were measured with, before the point robots' KL calibration
    beta_l=0.01,
)
# Measured on the 2-core CPU with the point robot's observation (x, y, d), seed 1 (2026-12-18, at 2e2887f):
# -19.77 at the first evaluation, -15.45 over epochs 46-50 (-17.9 at epoch 50), so a gain of 4.31. The gates are
# the measured values less 1.5: a last-5 mean of at least -16.95 and a gain of at least 2.81. The mean of the last
# 5 evaluations is less noisy than one.
THRESHOLD = -16.95
MIN_GAIN = 2.81
SEED = 1


def measure() -> tuple[float, float]:
    """(the first evaluation's adapt_return, the mean of the last 5) of the learning run."""
    cfg = make_config("point-robot", "globex", "cpu", LEARN)
    exp = Experiment(cfg, make_specs([SEED], {}))
    states = exp.init_state()
    rows = []
    for e in range(cfg.epochs):
        states, m = exp.epoch(states, e)
        exp.check_finite(m, e)
        rows.extend(exp.rows(m, e, 0.0))
    return rows[0]["adapt_return"], sum(r["adapt_return"] for r in rows[-5:]) / 5


def test_globex_learns_point_robot():
    """Trained in a subprocess with XLA's default optimisation level (the suite compiles at level 0,
    tests/conftest.py), where the gates were measured."""
    import json
    import os
    import subprocess
    import sys

    from tests.conftest import TEST_XLA_FLAG

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]),
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "").replace(TEST_XLA_FLAG, "").strip())
    code = ("import json, jax; jax.config.update('jax_default_matmul_precision', 'highest'); "
            "from tests.test_learning import measure; print(json.dumps(measure()))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True,
                          timeout=1800)
    assert proc.returncode == 0, proc.stderr[-4000:]
    first, last5 = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last5 >= THRESHOLD, (first, last5)
    assert last5 >= first + MIN_GAIN, (first, last5)
