"""A run directory's latest checkpoint, read back for the tools that need trained networks (probe, Fig. 3)."""

from __future__ import annotations


def restore_run(run_dir: str):
    """(Experiment, stacked TrainState of every run in it, the checkpoint's record) of `run_dir`'s latest
    checkpoint. Raises ConfigError (one line) for a directory that is not a finished or checkpointed run."""
    from experiments.train import load_run
    from globex_jax.checkpoint import Checkpoints
    from globex_jax.run import Experiment

    cfg, _, specs = load_run(run_dir)
    exp = Experiment(cfg, specs)
    record = dict(config=cfg.to_dict(), runs=[s.as_dict() for s in specs])
    ckpt = Checkpoints(run_dir, cfg.max_to_keep)
    try:
        states, meta = ckpt.restore_latest(exp.abstract_state, record)
    finally:
        ckpt.close()
    return exp, states, meta
