"""The algorithm floor: each algorithm's trainer and traced hyperparameters, chosen by name (config.ALGOS).

GLOBEX and PEARL share globex_jax/trainer.py; MetaCURE and GLOBEX-MetaCURE share globex_jax/algos/metacure (its
trainer, with MetaCURE's sequence encoder) and globex_jax/algos/globex_metacure (GLOBEX's global-local pair in
that encoder's place). The epoch driver (globex_jax/run.py) asks `algorithm(cfg.algo)` for its trainer, so no
trainer branches on another algorithm's name. Every trainer offers the same surface: init, epoch, evaluate,
loss_names, and a TrainState with params, test_tasks and env_steps.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from globex_jax.config import ALGOS, ConfigError, Hyper


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    make_trainer: Callable[[Any, Any], Any]  # (cfg, env) -> trainer
    hyper: type  # its traced hyperparameters: `hyper.from_config(cfg, overrides)`
    extra_metrics: tuple[str, ...] = ()  # metric keys beyond SPEC section 7's, in each evaluated epoch's row


def _core(cfg, env):
    from globex_jax.trainer import Trainer

    return Trainer(cfg, env)


def _metacure(cfg, env):
    from globex_jax.algos.metacure.trainer import MetaCureTrainer

    return MetaCureTrainer(cfg, env)


def _registry() -> dict[str, Algorithm]:
    from globex_jax.algos.metacure.hyper import MetaCureHyper

    family = ("all_episode_return", "r_int")
    return {
        "globex": Algorithm("globex", _core, Hyper),
        "pearl": Algorithm("pearl", _core, Hyper),
        "metacure": Algorithm("metacure", _metacure, MetaCureHyper, family),
        "globex-metacure": Algorithm("globex-metacure", _metacure, MetaCureHyper, family),
    }


def algorithm(name: str) -> Algorithm:
    registry = _registry()
    assert tuple(registry) == ALGOS, "config.ALGOS and the registry must name the same algorithms"
    if name not in registry:
        raise ConfigError(f"algo: unknown algorithm {name!r}; allowed: {', '.join(ALGOS)}")
    return registry[name]


def make_trainer(cfg, env):
    return algorithm(cfg.algo).make_trainer(cfg, env)
