"""Learning: GLOBEX on the point robot improves its adaptation return, seeds fixed.

For scale: going straight to the goal scores about -4.5, staying at the origin -20,
and the untrained policy about -25.
"""

import pytest

from globex_jax.config import make_config
from globex_jax.run import Experiment, make_specs

pytestmark = pytest.mark.slow  # 50 epochs of training, 3 seeds (make test-slow)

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
# Three seeds vmapped in one program, gated on their means: one seed's result moves with the machine's floating
# point and with the program it runs in (seed 1's last-5 mean: -15.45 alone on one 2-core CPU, at 2e2887f; on an
# AVX-512 one, -17.28 alone at c504562 and since, -16.90 among seeds 0-4 and -14.89 among seeds 0-2; the first
# evaluation, -19.77, the same in all), the mean of seeds 0-2 much less (-14.84 among seeds 0-4, -14.92 alone).
# Measured on the second machine, 2026-12-25, at 898b196: seeds 0, 1, 2 first evaluation -20.07 / -19.77 / -20.53,
# last-5 mean -15.08 / -14.89 / -14.79, so a mean of -14.92 and a mean gain of 5.20. The gates are about 2 below:
# a mean last-5 of at least -17.0 (staying at the origin scores -20) and a mean gain of at least 3.0. The mean of
# the last 5 evaluations is less noisy than one.
THRESHOLD = -17.0
MIN_GAIN = 3.0
SEEDS = (0, 1, 2)


def measure() -> tuple[list[float], list[float]]:
    """Per seed of SEEDS: (the first evaluation's adapt_return, the mean of the last 5) of the learning run."""
    cfg = make_config("point-robot", "globex", "cpu", LEARN)
    exp = Experiment(cfg, make_specs(list(SEEDS), {}))
    states = exp.init_state()
    rows = []
    for e in range(cfg.epochs):
        states, m = exp.epoch(states, e)
        exp.check_finite(m, e)
        rows.extend(exp.rows(m, e, 0.0))
    by_seed = {s: [r["adapt_return"] for r in rows if r["seed"] == s] for s in SEEDS}
    assert all(len(v) == cfg.epochs for v in by_seed.values()), {s: len(v) for s, v in by_seed.items()}
    return [v[0] for v in by_seed.values()], [sum(v[-5:]) / 5 for v in by_seed.values()]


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
    mean_first, mean_last5 = sum(first) / len(first), sum(last5) / len(last5)
    assert mean_last5 >= THRESHOLD, (first, last5)
    assert mean_last5 >= mean_first + MIN_GAIN, (first, last5)
