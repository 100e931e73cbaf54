"""Run configuration: static fields, traced hyperparameters, presets and validation.

Names follow SPEC section 7. The loss weights, learning rates, `reward_scale`,
`gamma` and `tau` are traced (they live in `Hyper`, a pytree, so a sweep is a
vmap); every other field is static and shapes the compiled program.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
from flax import struct

from envs.registry import NEWTON_LOOPS, no_solver_refusal

ALGOS = ("globex", "pearl", "metacure", "globex-metacure")
# The MetaCURE family (SPEC_METACURE.md): an exploration policy pi_e beside the exploitation policy, one trainer
# (globex_jax/algos/metacure) with MetaCURE's sequence encoder or GLOBEX's global-local pair.
METACURE_ALGOS = ("metacure", "globex-metacure")
ENCODERS = ("snail", "lstm")
ORACLES = ("per_task", "one_hot")
PRESETS = ("paper", "cpu", "tiny")
LOCAL_PRIORS = ("previous", "normal")
LOCAL_INITS = ("encoder_zero", "normal")
LOCAL_ENCODERS = ("mlp", "gru")
MI_NEGATIVES = ("all_pairs", "other_tasks")
EVAL_BELIEFS = ("reset", "chain")
MATMUL_PRECISIONS = ("highest", "high", "default")
COMPUTE_DTYPES = ("float32", "bfloat16")
# the networks compute_dtype applies to: every one, the SAC networks (policy, Q, V), or the critics (Q, V) only
COMPUTE_DTYPE_SCOPES = ("all", "rl", "critics")

TRACED_FIELDS = (
    "beta_g",
    "beta_l",
    "c_trans",
    "c_mi",
    "reward_scale",
    "gamma",
    "tau",
    "lr_encoder",
    "lr_q",
    "lr_v",
    "lr_policy",
    "lr_mi",
    # the MetaCURE family's (SPEC_METACURE section 10)
    "kl_lambda",
    "intrinsic_weight",
    "lr_decoder",
    "lr_oracle",
    "lr_policy_e",
)

SIZE_FIELDS = (
    "latent_dim",
    "batch_size",
    "context_batch",
    "meta_batch",
    "num_train_tasks",
    "num_test_tasks",
    "initial_steps",
    "tasks_per_epoch",
    "prior_steps",
    "posterior_steps",
    "grad_steps_per_epoch",
    "epochs",
    "exploration_episodes",
    "eval_every",
    "checkpoint_every",
    "max_to_keep",
    "club_hidden",
    "explore_meta_episodes",
    "explore_init_meta_episodes",
    "belief_every",
    "belief_every_eval",
)
# Size fields that may be 0 for the MetaCURE family, whose configs collect no initial pi steps (MetaWorld) or no
# posterior_steps beside extra_rl_steps (cheetah-vel-sparse); extra_rl_steps may be 0 for every algorithm.
METACURE_MAY_BE_ZERO = ("initial_steps", "posterior_steps")


class ConfigError(ValueError):
    """A user-caused configuration error; the message names the field and what is allowed."""


@dataclasses.dataclass(frozen=True)
class Config:
    env: str = "point-robot"
    algo: str = "globex"
    # sizes and schedule
    latent_dim: int = 5
    batch_size: int = 256
    context_batch: int = 64
    meta_batch: int = 16
    num_train_tasks: int = 80
    num_test_tasks: int = 20
    initial_steps: int = 200
    tasks_per_epoch: int = 5
    prior_steps: int = 200
    posterior_steps: int = 200
    grad_steps_per_epoch: int = 1000
    epochs: int = 100
    # network widths (the `cpu` preset narrows them)
    encoder_hidden: tuple[int, ...] = (200, 200, 200)
    decoder_hidden: tuple[int, ...] = (200, 200)
    rl_hidden: tuple[int, ...] = (300, 300, 300)
    club_hidden: int = 32
    # loss weights and optimisation (traced)
    beta_g: float = 0.01
    beta_l: float = 0.01
    c_trans: float = 1.0
    c_mi: float = 0.1
    reward_scale: float = 5.0
    gamma: float = 0.99
    tau: float = 0.005
    lr_encoder: float = 3e-4
    lr_q: float = 3e-4
    lr_v: float = 3e-4
    lr_policy: float = 3e-4
    lr_mi: float = 3e-4
    # evaluation
    exploration_episodes: int = 2
    # reset: every test task explores from the prior; chain: the authors' protocol, each test task from the
    # previous one's posterior (run beside the epochs, reported as *_chain metrics; SPEC section 4)
    eval_belief: str = "reset"
    # switches; None means "the environment's default" (SPEC section 5)
    use_next_obs_in_context: bool | None = None
    local_prior: str = "previous"
    local_init: str = "encoder_zero"
    # the local encoder's structure (Fig. 8): mlp (one transition) or gru (a GRU over the episode's
    # transitions, trained on context segments of local_segment consecutive steps; 0 = the episode length H)
    local_encoder: str = "mlp"
    local_segment: int = 0
    mi_negatives: str = "all_pairs"
    first_posterior_from_prior: bool = True
    sample_global_embedding: bool = True
    sample_local_embedding: bool = True
    # run control
    eval_every: int = 1
    checkpoint_every: int = 10
    max_to_keep: int = 3
    matmul_precision: str = "highest"
    compute_dtype: str = "float32"
    # which networks compute in compute_dtype (the others in float32): all, rl (policy and critics) or critics
    compute_dtype_scope: str = "all"
    # round the hidden widths of the MLPs, policy and critics up to a multiple of this, with the extra units held
    # at exactly zero (globex_jax/networks.py); 0 = off
    pad_hidden_to: int = 0
    # compute the dense layers' gradient sums over the batch (bias and thin-output kernel gradients) as GEMMs
    # (GemmDense, globex_jax/networks.py): the same parameters and function; False = flax's nn.Dense
    gemm_reductions: bool = False
    # the critics' MLPs (Q1, Q2, V, target V) as fused Pallas kernels (globex_jax/kernels.py): the same
    # parameters and function; needs compute_dtype bfloat16 and rl_hidden widths, padded, in multiples of 64
    fused_critics: bool = False
    # Q1 and Q2 applied as one network over their stacked parameters (a vmap): the first layers as one GEMM over
    # the shared input, the later ones as batched GEMMs; the same parameters, function and gradients
    paired_critics: bool = False
    # GLOBEX's MLP encoders applied together: q_g, q_l and q_l's prior on the context rows as one vmap over their
    # stacked parameters, and q_l on the RL rows' two contexts as one apply; the same parameters and function
    paired_encoders: bool = False
    # the MuJoCo envs' Newton loop: while (MJX's own) or fixed (a loop of the solver's iterations trips with
    # the same results; envs/mjx_base.py); the environment is built with it (envs.registry.make_env)
    newton_loop: str = "while"
    # test-only fault injection: poison this loss with NaN at this epoch (-1 = never)
    debug_nan_epoch: int = -1
    debug_nan_loss: str = "q"
    # The MetaCURE family (SPEC_METACURE section 10); see FIELD_DOCS and README "MetaCURE and GLOBEX-MetaCURE"
    kl_lambda: float = 1e-3
    intrinsic_weight: float = 0.2
    lr_decoder: float = 3e-4
    lr_oracle: float = 3e-4
    lr_policy_e: float = 3e-4
    explore_meta_episodes: int = 2
    explore_init_meta_episodes: int = 3
    extra_rl_steps: int = 0
    belief_every: int = 1
    belief_every_eval: int = 1
    consider_dynamics: bool = False
    encoder: str = "snail"
    oracle: str = "per_task"
    pair_rl_with_context_rows: bool = True

    def replace(self, **kw) -> Config:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ConfigError(f"unknown config field(s): {', '.join(unknown)}; {LIST_FIELDS_HINT}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


@struct.dataclass
class Hyper:
    """Traced hyperparameters: float leaves, so a sweep stacks them and vmaps."""

    beta_g: jnp.ndarray
    beta_l: jnp.ndarray
    c_trans: jnp.ndarray
    c_mi: jnp.ndarray
    reward_scale: jnp.ndarray
    gamma: jnp.ndarray
    tau: jnp.ndarray
    lr_encoder: jnp.ndarray
    lr_q: jnp.ndarray
    lr_v: jnp.ndarray
    lr_policy: jnp.ndarray
    lr_mi: jnp.ndarray

    @classmethod
    def from_config(cls, cfg: Config, overrides: dict[str, float] | None = None) -> Hyper:
        return cls(**traced_values(cls, cfg, overrides))


def traced_values(cls, cfg: Config, overrides: dict[str, float] | None = None) -> dict[str, jnp.ndarray]:
    """The float32 leaves of a traced-hyperparameter class `cls` (its own fields only) from cfg and overrides;
    an override of a field `cls` lacks is one its algorithm never reads."""
    names = [f.name for f in dataclasses.fields(cls)]
    vals = {k: getattr(cfg, k) for k in names}
    vals.update({k: v for k, v in (overrides or {}).items() if k in vals})
    return {k: jnp.asarray(v, jnp.float32) for k, v in vals.items()}


# ---------------------------------------------------------------------------
# Presets (SPEC section 6)
# ---------------------------------------------------------------------------

# Meta-World's ML1 tasks (envs/metaworld.py); -sparse: MetaCURE's reward (paid only on success)
METAWORLD_ENVS = ("reach", "reach-sparse", "reach-wall", "reach-wall-sparse")

_POINT = dict(
    num_train_tasks=80,
    num_test_tasks=20,
    initial_steps=200,
    tasks_per_epoch=5,
    prior_steps=200,
    posterior_steps=200,
    meta_batch=16,
    context_batch=64,
    batch_size=256,
    grad_steps_per_epoch=1000,
    reward_scale=100.0,
    epochs=100,
)

PAPER: dict[str, dict[str, Any]] = {
    "point-robot": dict(_POINT),
    "point-robot-xy": dict(_POINT),
    "sparse-point-robot": dict(_POINT, gamma=0.9),
    "point-robot-oracle": dict(_POINT),  # the diagnostic upper bound: point-robot with the goal observed
    "cheetah-vel": dict(
        epochs=200, num_train_tasks=100, num_test_tasks=30, initial_steps=2000, tasks_per_epoch=5,
        prior_steps=400, posterior_steps=600, grad_steps_per_epoch=2000, batch_size=256,
        context_batch=100, meta_batch=16, beta_g=0.01, beta_l=0.01, c_trans=1.0, c_mi=0.1,
    ),
    # MetaCURE's task and config (SPEC_METACURE section 7) for every algorithm: MetaCURE's extra RL posterior
    # steps (RL buffer only) are the posterior_steps of GLOBEX and PEARL; one exploration episode at test. The
    # GLOBEX weights are cheetah-vel's (SPEC_METACURE section 8).
    "cheetah-vel-sparse": dict(
        epochs=5000, num_train_tasks=100, num_test_tasks=30, latent_dim=2, initial_steps=256, tasks_per_epoch=5,
        prior_steps=256, posterior_steps=256, grad_steps_per_epoch=1000, batch_size=64, context_batch=64,
        meta_batch=16, exploration_episodes=1, reward_scale=10.0, beta_g=0.01, beta_l=0.01, c_trans=1.0,
        c_mi=0.1,
    ),
    # MetaWorld (SPEC_METACURE sections 6.2 and 7): MetaCURE's configs for every algorithm, as cheetah-vel-sparse.
    # MetaCURE's 300 posterior and 300 extra RL steps (RL buffer only) are the posterior_steps of GLOBEX and PEARL;
    # its initial pi_e data (2 meta-episodes of 3 x 150 steps) their 900 initial prior steps [dev]; 3 exploration
    # episodes at test. The GLOBEX weights are cheetah-vel's (SPEC_METACURE section 8).
    **{name: dict(
        epochs=5000, num_train_tasks=50, num_test_tasks=10, latent_dim=4, initial_steps=900, tasks_per_epoch=5,
        prior_steps=300, posterior_steps=600, grad_steps_per_epoch=1500, batch_size=64, context_batch=64,
        meta_batch=16, exploration_episodes=3, reward_scale=1.0, beta_g=0.01, beta_l=0.01, c_trans=1.0, c_mi=0.1,
    ) for name in METAWORLD_ENVS},
    "cheetah-dir": dict(
        epochs=1000, num_train_tasks=2, num_test_tasks=2, initial_steps=2000, tasks_per_epoch=5,
        prior_steps=1000, posterior_steps=1000, grad_steps_per_epoch=2000, batch_size=256,
        context_batch=256, meta_batch=4, beta_g=0.01, beta_l=0.01, c_trans=1.0, c_mi=0.05,
    ),
    "ant-dir": dict(
        epochs=500, num_train_tasks=2, num_test_tasks=2, initial_steps=2000, tasks_per_epoch=5,
        prior_steps=400, posterior_steps=600, grad_steps_per_epoch=4000, batch_size=256,
        context_batch=256, meta_batch=4,
    ),
    "humanoid-dir": dict(
        epochs=500, num_train_tasks=100, num_test_tasks=30, initial_steps=2000, tasks_per_epoch=5,
        prior_steps=400, posterior_steps=600, grad_steps_per_epoch=4000, batch_size=256,
        context_batch=256, meta_batch=16,
    ),
    "hopper-rand-params": dict(
        epochs=600, num_train_tasks=40, num_test_tasks=10, initial_steps=2000, tasks_per_epoch=5,
        prior_steps=400, posterior_steps=600, grad_steps_per_epoch=4000, batch_size=256,
        context_batch=100, meta_batch=10, beta_g=0.1, beta_l=0.1, c_trans=1.0, c_mi=0.1,
    ),
    "walker-rand-params": dict(
        epochs=600, num_train_tasks=40, num_test_tasks=10, initial_steps=2000, tasks_per_epoch=5,
        prior_steps=400, posterior_steps=600, grad_steps_per_epoch=4000, batch_size=256,
        context_batch=100, meta_batch=10, beta_g=0.01, beta_l=0.01, c_trans=0.1, c_mi=0.1,
    ),
}

# The KL weights of the point robots, calibrated (`scripts/gpu_point_robots.sh`, `python -m experiments.calibrate`;
# results/point-robots): 0.01, 1, 4 and 10 on seeds 100-102 of the `cpu` preset, eval_belief=chain, one NVIDIA H200,
# 2026-12-22; the best mean final performance (reset protocol) over those seeds. GLOBEX's is beta_g = beta_l, tied.
# Every preset takes them; point-robot-oracle (a diagnostic) keeps 0.01 and PEARL's 0.1.
CALIBRATED_KL: dict[str, dict[str, float]] = {
    "point-robot": {"globex": 10.0, "pearl": 0.01},
    "point-robot-xy": {"globex": 1.0, "pearl": 10.0},
    "sparse-point-robot": {"globex": 10.0, "pearl": 1.0},
}

# The MetaCURE family's settings over PAPER's (SPEC_METACURE section 7). An env without an entry gets PAPER's
# schedule with batch_size = context_batch (MetaCURE pairs RL row j with context position j).
METACURE_PAPER: dict[str, dict[str, Any]] = {
    "cheetah-vel-sparse": dict(
        posterior_steps=0, extra_rl_steps=256, explore_meta_episodes=2, explore_init_meta_episodes=3,
        belief_every=1, belief_every_eval=1, kl_lambda=1e-3, intrinsic_weight=0.2,
    ),
}
# MetaWorld: MetaCURE's metaworld-reach*-metacure configs (SPEC_METACURE section 7): no initial pi steps, 2 initial
# pi_e meta-episodes, pi's 300 prior, 300 posterior and 300 extra steps per draw, the belief refreshed every 15 steps,
# the LSTM encoder, one one-hot oracle network and next-state prediction in the intrinsic reward.
for _name in METAWORLD_ENVS:
    METACURE_PAPER[_name] = dict(
        initial_steps=0, posterior_steps=300, extra_rl_steps=300, explore_meta_episodes=2,
        explore_init_meta_episodes=2, belief_every=15, belief_every_eval=15, kl_lambda=0.1, intrinsic_weight=0.2,
        consider_dynamics=True, encoder="lstm", oracle="one_hot",
    )
# The point robots: PAPER's tasks, schedule and reward scale; MetaCURE's sparse-point-robot config for its own
# settings (its rows per task, 64 = its context length, and kl_lambda 1e-3), 2 exploration episodes as GLOBEX's.
_METACURE_POINT = dict(batch_size=64, context_batch=64, explore_meta_episodes=2, explore_init_meta_episodes=2,
                       kl_lambda=1e-3)
for _name in ("point-robot", "point-robot-xy", "sparse-point-robot", "point-robot-oracle"):
    METACURE_PAPER[_name] = dict(_METACURE_POINT)
# MetaCURE's encoder embeds each token with a C-64-64-64 ReLU MLP before its sequence model; GLOBEX-MetaCURE keeps
# GLOBEX's encoder widths.
METACURE_ENCODER_HIDDEN = (64, 64, 64)

# The `cpu` preset keeps the paper's algorithm and loss settings and shrinks only
# size fields (widths, batches, gradient steps, epochs) so the demo fits a 2-core CPU.
CPU_SIZES: dict[str, Any] = dict(
    encoder_hidden=(64, 64),
    decoder_hidden=(64, 64),
    rl_hidden=(128, 128, 128),  # three layers, as the paper's: two-layer critics learned far slower here
    batch_size=64,
    context_batch=32,
    meta_batch=4,
    grad_steps_per_epoch=500,
)
CPU_EPOCHS: dict[str, int] = {"point-robot": 100, "point-robot-xy": 100, "sparse-point-robot": 100,
                              "point-robot-oracle": 100}
# On the point robots the `cpu` preset keeps the paper's meta_batch of 16 tasks and halves the rows per task
# instead: over three seeds and 100 epochs this beat meta_batch 4 x batch 64 on every seed (last-10 mean -13.9
# against -17.3; BENCHMARKS.md, sixth round), for about 1.5x the epoch time.
CPU_POINT_SIZES: dict[str, Any] = dict(meta_batch=16, batch_size=32)

TINY_SIZES: dict[str, Any] = dict(
    encoder_hidden=(16, 16),
    decoder_hidden=(16,),
    rl_hidden=(16, 16),
    club_hidden=8,
    batch_size=8,
    context_batch=8,
    meta_batch=2,
    num_train_tasks=3,
    num_test_tasks=2,
    tasks_per_epoch=2,
    grad_steps_per_epoch=5,
    exploration_episodes=2,
    epochs=2,
)


def _tiny_steps(episode_length: int) -> dict[str, int]:
    return dict(initial_steps=episode_length, prior_steps=episode_length, posterior_steps=episode_length)


def make_config(
    env: str = "point-robot",
    algo: str = "globex",
    preset: str = "paper",
    overrides: dict[str, Any] | None = None,
    episode_length: int | None = None,
) -> Config:
    """Build a config from a preset, then apply user overrides (validated later)."""
    if algo not in ALGOS:
        raise ConfigError(f"algo: unknown algorithm {algo!r}; allowed: {', '.join(ALGOS)}")
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    if env not in PAPER:
        raise ConfigError(f"env: no preset for environment {env!r}; allowed: {', '.join(sorted(PAPER))}")
    kw: dict[str, Any] = dict(PAPER[env])
    metacure = algo in METACURE_ALGOS
    if algo == "pearl":
        kw["beta_g"] = 0.1  # PEARL's KL weight (SPEC section 6)
    if algo in CALIBRATED_KL.get(env, {}):
        kw["beta_g"] = CALIBRATED_KL[env][algo]
        if algo == "globex":
            kw["beta_l"] = CALIBRATED_KL[env][algo]  # tied: the calibration swept beta_g = beta_l
    if metacure:
        kw.update(METACURE_PAPER.get(env, dict(batch_size=kw["context_batch"])))
        if algo == "metacure":
            kw["encoder_hidden"] = METACURE_ENCODER_HIDDEN
    if preset == "cpu":
        kw.update(CPU_SIZES)
        kw["epochs"] = CPU_EPOCHS.get(env, 5)
        if env in CPU_EPOCHS:
            kw.update(CPU_POINT_SIZES)
        else:  # MuJoCo on a CPU: keep one epoch's collection small
            kw.update(initial_steps=400, prior_steps=200, posterior_steps=200, grad_steps_per_epoch=100)
        if metacure:
            kw["batch_size"] = kw["context_batch"]
            if env not in CPU_EPOCHS:
                kw.update(posterior_steps=0, extra_rl_steps=200)
    elif preset == "tiny":
        kw.update(TINY_SIZES)
        if env in ("cheetah-dir", "ant-dir"):
            kw.update(num_train_tasks=2, num_test_tasks=2)
        H = episode_length or 20
        kw.update(_tiny_steps(H))
        if metacure:  # two posterior slots (the first from the prior) and one extra slot
            kw.update(explore_meta_episodes=1, explore_init_meta_episodes=1, posterior_steps=2 * H,
                      extra_rl_steps=H)
    kw.update(overrides or {})
    known = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(kw) - known)
    if unknown:
        raise ConfigError(f"unknown config field(s): {', '.join(unknown)}; {LIST_FIELDS_HINT}")
    return Config(env=env, algo=algo, **kw)


def coerce_value(field: str, text: str) -> Any:
    """Parse a command-line value for `field` by that field's declared type."""
    fields = {f.name: f for f in dataclasses.fields(Config)}
    if field not in fields:
        raise ConfigError(f"unknown config field {field!r}; {LIST_FIELDS_HINT}")
    default = getattr(Config(), field)
    t = fields[field].type
    try:
        if isinstance(default, bool) or "bool" in str(t):
            low = text.strip().lower()
            if low in ("true", "1", "yes"):
                return True
            if low in ("false", "0", "no"):
                return False
            raise ValueError
        if isinstance(default, tuple):
            return tuple(int(x) for x in text.replace("x", ",").split(",") if x)
        if isinstance(default, int):
            f = float(text)
            if f != int(f):
                raise ValueError
            return int(f)
        if isinstance(default, float):
            return float(text)
        return text
    except ValueError:
        kind = type(default).__name__ if default is not None else "bool"
        raise ConfigError(f"{field}: expected a {kind}, got {text!r}") from None


def validate(cfg: Config, env: Any) -> None:
    """Reject a bad config before anything compiles. `env` is the MetaEnv instance."""

    def bad(field: str, msg: str) -> None:
        raise ConfigError(f"{field}: {msg}")

    if cfg.algo not in ALGOS:
        bad("algo", f"unknown algorithm {cfg.algo!r}; allowed: {', '.join(ALGOS)}")
    metacure = cfg.algo in METACURE_ALGOS
    for name in SIZE_FIELDS + ("extra_rl_steps",):
        v = getattr(cfg, name)
        zero_ok = name == "extra_rl_steps" or (metacure and name in METACURE_MAY_BE_ZERO)
        if isinstance(v, bool) or not isinstance(v, int):
            bad(name, f"expected a {'non-negative' if zero_ok else 'positive'} integer, got {v!r}")
        if v < 0 or (v == 0 and not zero_ok):
            bad(name, f"must be {'>= 0' if zero_ok else 'positive'}, got {v}")
    for name in ("encoder_hidden", "decoder_hidden", "rl_hidden"):
        v = getattr(cfg, name)
        if not isinstance(v, tuple) or not v or any(isinstance(w, bool) or not isinstance(w, int) or w <= 0 for w in v):
            bad(name, f"expected a non-empty list of positive integers, got {v!r}")
    for name in TRACED_FIELDS:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            bad(name, f"expected a finite number, got {v!r}")
    for name in ("beta_g", "beta_l", "c_trans", "c_mi", "kl_lambda", "intrinsic_weight"):
        if getattr(cfg, name) < 0:
            bad(name, f"must be >= 0, got {getattr(cfg, name)}")
    for name in ("lr_encoder", "lr_q", "lr_v", "lr_policy", "lr_mi", "lr_decoder", "lr_oracle", "lr_policy_e",
                 "reward_scale"):
        if getattr(cfg, name) <= 0:
            bad(name, f"must be > 0, got {getattr(cfg, name)}")
    if not 0.0 <= cfg.gamma < 1.0:
        bad("gamma", f"must be in [0, 1), got {cfg.gamma}")
    if not 0.0 < cfg.tau <= 1.0:
        bad("tau", f"must be in (0, 1], got {cfg.tau}")
    choices = dict(
        local_prior=LOCAL_PRIORS, local_init=LOCAL_INITS, local_encoder=LOCAL_ENCODERS,
        mi_negatives=MI_NEGATIVES, eval_belief=EVAL_BELIEFS, matmul_precision=MATMUL_PRECISIONS,
        compute_dtype=COMPUTE_DTYPES, compute_dtype_scope=COMPUTE_DTYPE_SCOPES, encoder=ENCODERS, oracle=ORACLES,
        newton_loop=NEWTON_LOOPS,
    )
    for name, allowed in choices.items():
        if getattr(cfg, name) not in allowed:
            bad(name, f"got {getattr(cfg, name)!r}; allowed: {', '.join(allowed)}")
    for name in ("first_posterior_from_prior", "sample_global_embedding", "sample_local_embedding",
                 "consider_dynamics", "pair_rl_with_context_rows", "gemm_reductions",
                 "fused_critics", "paired_critics", "paired_encoders"):
        if not isinstance(getattr(cfg, name), bool):
            bad(name, f"expected true or false, got {getattr(cfg, name)!r}")
    if cfg.use_next_obs_in_context is not None and not isinstance(cfg.use_next_obs_in_context, bool):
        bad("use_next_obs_in_context", f"expected true or false, got {cfg.use_next_obs_in_context!r}")
    if cfg.env != env.name:
        bad("env", f"config names {cfg.env!r} but the environment is {env.name!r}")
    solver = getattr(env, "solver", None)
    if solver is None and cfg.newton_loop != "while":
        bad("newton_loop", no_solver_refusal(cfg.env))
    if solver is not None and (solver.newton_loop or "while") != cfg.newton_loop:
        bad("newton_loop", f"the config asks for {cfg.newton_loop!r} but the environment was built with "
                           f"{solver.newton_loop or 'while'!r}; build it with envs.registry.make_env({cfg.env!r}, "
                           f"newton_loop={cfg.newton_loop!r})")
    if getattr(env, "fixed_tasks", False):
        n = 2
        if cfg.num_train_tasks != n or cfg.num_test_tasks != n:
            bad("num_train_tasks", f"{cfg.env} has exactly {n} tasks (test = train); set num_train_tasks=num_test_tasks={n}")
    H = env.episode_length
    if isinstance(cfg.local_segment, bool) or not isinstance(cfg.local_segment, int):
        bad("local_segment", f"expected an integer, got {cfg.local_segment!r}")
    if cfg.local_encoder == "gru" and not 0 <= cfg.local_segment <= H:
        bad("local_segment", f"must be in [0, {H}] (0: the episode length {H}), got {cfg.local_segment}")
    if cfg.local_encoder == "mlp" and cfg.local_segment != 0:
        bad("local_segment", "only local_encoder=gru samples context segments; leave it 0 with mlp")
    if isinstance(cfg.pad_hidden_to, bool) or not isinstance(cfg.pad_hidden_to, int) or cfg.pad_hidden_to < 0:
        bad("pad_hidden_to", f"expected an integer >= 0 (0: off), got {cfg.pad_hidden_to!r}")
    if cfg.compute_dtype_scope != "all" and cfg.compute_dtype == "float32":
        bad("compute_dtype_scope", f"{cfg.compute_dtype_scope!r} picks the networks that compute below float32; "
                                   "it needs compute_dtype=bfloat16 (at float32 leave it all)")
    if metacure:
        if cfg.pad_hidden_to:
            bad("pad_hidden_to", f"{cfg.algo}'s networks are not padded; leave it 0")
        if cfg.compute_dtype_scope != "all":
            bad("compute_dtype_scope", f"{cfg.algo}'s networks all compute in compute_dtype; leave it all")
        if cfg.gemm_reductions:
            bad("gemm_reductions", f"{cfg.algo}'s networks do not use GemmDense; leave it false")
        if cfg.fused_critics:
            bad("fused_critics", f"{cfg.algo}'s critics are not fused; leave it false")
        if cfg.paired_critics:
            bad("paired_critics", f"{cfg.algo}'s critics are not paired; leave it false")
        if cfg.paired_encoders:
            bad("paired_encoders", f"{cfg.algo}'s encoders are not paired; leave it false")
        _validate_metacure(cfg, env, bad)
        return
    if cfg.paired_encoders is True and (cfg.algo != "globex" or cfg.local_encoder != "mlp"):
        bad("paired_encoders", "pairs GLOBEX's two MLP encoders (algo=globex, local_encoder=mlp); got "
            f"algo={cfg.algo}, local_encoder={cfg.local_encoder}")
    if cfg.fused_critics is True:
        _validate_fused_critics(cfg, bad)
        if cfg.paired_critics is True:
            bad("paired_critics", "the fused kernels run each critic on its own; set fused_critics=false or "
                "paired_critics=false")
    # Sampling is with replacement, but a batch larger than the buffer it is drawn from is a mistake.
    ctx_rows = max(slots(cfg.initial_steps, H), slots(cfg.prior_steps, H)) * H
    if cfg.context_batch > ctx_rows:
        bad("context_batch", f"{cfg.context_batch} is larger than the context buffer's {ctx_rows} rows per task "
            f"(initial_steps or prior_steps, in whole episodes of {H} steps)")
    p, q, i = (slots(x, H) for x in (cfg.prior_steps, cfg.posterior_steps, cfg.initial_steps))
    rl_rows = i * H + cfg.epochs * cfg.tasks_per_epoch * (p + q) * H
    if rl_rows >= 2**31:  # buffer rows are indexed with int32
        bad("epochs", f"the schedule gives a task's RL buffer up to {rl_rows} rows, more than int32 indices "
            "reach; shorten it (epochs, tasks_per_epoch, prior_steps, posterior_steps)")
    if cfg.batch_size > rl_rows:
        bad("batch_size", f"{cfg.batch_size} is larger than the {rl_rows} rows a task's RL buffer can hold")
    if cfg.mi_negatives == "other_tasks" and cfg.meta_batch < 2:
        bad("mi_negatives", "other_tasks needs meta_batch >= 2")
    if cfg.debug_nan_loss not in LOSS_NAMES:
        bad("debug_nan_loss", f"got {cfg.debug_nan_loss!r}; allowed: {', '.join(LOSS_NAMES)}")


LOSS_NAMES = ("q", "v", "policy", "transition", "kl_g", "kl_l", "mi", "club")


def metacure_loss_names(cfg: Config) -> tuple[str, ...]:
    """The MetaCURE family's loss terms in update order (SPEC_METACURE sections 3 and 10)."""
    dyn = cfg.consider_dynamics
    if cfg.algo == "globex-metacure":
        context = ("club", "q", "transition", "kl_g", "kl_l", "mi")
    else:
        context = ("q", "kl")
    return context + ("v", "policy", "dec_r") + ("dec_s",) * dyn + ("oracle_r",) + ("oracle_s",) * dyn + (
        "q_e", "v_e", "policy_e")


def _validate_metacure(cfg: Config, env: Any, bad) -> None:
    """The MetaCURE family's own checks (validate's tail for it)."""
    H = env.episode_length
    if env.can_terminate:
        bad("env", f"{cfg.algo} runs environments that never terminate (its meta-episodes have no early end); "
            f"{cfg.env} can terminate")
    if cfg.batch_size != cfg.context_batch:
        bad("batch_size", f"{cfg.algo} pairs RL row j with context position j (SPEC_METACURE section 3), so "
            f"batch_size must equal context_batch; got {cfg.batch_size} and {cfg.context_batch}")
    if cfg.eval_belief != "reset":
        bad("eval_belief", f"{cfg.algo} explores every test task from an empty context; only reset is allowed")
    if cfg.algo == "globex-metacure" and cfg.local_encoder != "mlp":
        bad("local_encoder", "globex-metacure's local encoder is its MLP over the last transition; only mlp is "
            f"allowed, got {cfg.local_encoder!r}")
    E, X, X0 = cfg.exploration_episodes, 2 * cfg.explore_meta_episodes, cfg.explore_init_meta_episodes
    paths = X0 + cfg.epochs * cfg.tasks_per_epoch * X
    pi = slots(cfg.prior_steps, H) + slots(cfg.posterior_steps, H) + slots(cfg.extra_rl_steps, H)
    rl_rows = X0 * E * H + slots(cfg.initial_steps, H) * H + cfg.epochs * cfg.tasks_per_epoch * (X * E + pi) * H
    if max(rl_rows, paths * E * H) >= 2**31:  # buffer rows are indexed with int32
        bad("epochs", f"the schedule gives a task's RL buffer up to {rl_rows} rows, more than int32 indices "
            "reach; shorten it (epochs, tasks_per_epoch, the steps per draw)")
    if cfg.debug_nan_loss not in metacure_loss_names(cfg):
        bad("debug_nan_loss", f"got {cfg.debug_nan_loss!r}; allowed: {', '.join(metacure_loss_names(cfg))}")


def slots(steps: int, episode_length: int) -> int:
    """Episode slots run side by side to collect `steps` (each exactly H steps long)."""
    return -(-steps // episode_length)


def use_next_obs(cfg: Config, env: Any) -> bool:
    if cfg.use_next_obs_in_context is None:
        return bool(env.use_next_obs_in_context)
    return cfg.use_next_obs_in_context


# ---------------------------------------------------------------------------
# Field documentation: `python -m experiments.train --list-fields` prints it with each preset's default.
# ---------------------------------------------------------------------------

def _validate_fused_critics(cfg: Config, bad) -> None:
    """fused_critics: the kernels take bfloat16 inputs, and hidden widths in whole [rows, 64] tiles."""
    from globex_jax.kernels import TILE
    from globex_jax.networks import padded

    if cfg.compute_dtype != "bfloat16":
        bad("fused_critics", f"the fused kernels compute in bfloat16; set compute_dtype=bfloat16 (got "
            f"{cfg.compute_dtype})")
    widths = [padded(w, cfg.pad_hidden_to) for w in cfg.rl_hidden]
    if any(w % TILE for w in widths):
        bad("fused_critics", f"needs every rl_hidden width, padded, a multiple of {TILE}; got "
            f"{'-'.join(map(str, widths))} (rl_hidden {'-'.join(map(str, cfg.rl_hidden))}, pad_hidden_to "
            f"{cfg.pad_hidden_to}): set pad_hidden_to={TILE}")


FIELD_DOCS: dict[str, str] = {
    "env": "the meta-task environment (--env)",
    "algo": "the algorithm (--algo): globex, pearl, metacure or globex-metacure",
    "latent_dim": "L, the size of z_g and of z_l",
    "batch_size": "RL rows per task per gradient step",
    "context_batch": "context rows per task per gradient step (N of the product of Gaussians), and the rows a "
                     "posterior episode's z_g is inferred from",
    "meta_batch": "training tasks per gradient step, drawn with replacement",
    "num_train_tasks": "training tasks, sampled once per seed",
    "num_test_tasks": "held-out test tasks, sampled once per seed with their own key",
    "initial_steps": "steps collected per training task before training, z_g from the prior",
    "tasks_per_epoch": "training tasks drawn (with replacement) for each epoch's collection",
    "prior_steps": "steps per draw with z_g from the prior (into both buffers)",
    "posterior_steps": "steps per draw with z_g from the posterior of that draw's prior data (RL buffer only)",
    "grad_steps_per_epoch": "fused gradient steps per epoch",
    "epochs": "epochs of collection, training and evaluation",
    "encoder_hidden": "hidden widths of the global and local encoders, e.g. 200,200,200",
    "decoder_hidden": "hidden widths of the transition decoder",
    "rl_hidden": "hidden widths of the policy, Q1, Q2 and V",
    "club_hidden": "hidden width of the vCLUB network g",
    "beta_g": "weight of KL_g in the encoder loss (PEARL: its KL weight)",
    "beta_l": "weight of KL_l (divided by context_batch, as in the authors' code)",
    "c_trans": "weight of the transition loss (Eq. 1)",
    "c_mi": "weight of the vCLUB bound on I(z_g; z_l) (Eq. 3)",
    "reward_scale": "scale of the reward in the Q target and the decoder's target; SAC's inverse temperature",
    "gamma": "discount factor",
    "tau": "Polyak rate of the target V",
    "lr_encoder": "Adam learning rate of the encoders and the decoder",
    "lr_q": "Adam learning rate of Q1 and Q2",
    "lr_v": "Adam learning rate of V",
    "lr_policy": "Adam learning rate of the policy",
    "lr_mi": "Adam learning rate of the vCLUB network g (Eq. 4)",
    "exploration_episodes": "exploration episodes per test task before the adaptation episode",
    "eval_belief": "meta-test belief: reset (every test task explores from the prior) or chain (the authors' "
                   "protocol: each test task explores from the previous one's posterior; reported as *_chain "
                   "metrics beside the reset protocol's)",
    "use_next_obs_in_context": "include s' in the context tuple; unset: the environment's default",
    "local_prior": "prior of KL_l: previous (q_l(.|c_{t-1})) or normal (N(0, I), Fig. 9)",
    "local_init": "z_l at an episode's start: encoder_zero (q_l(.|0)) or normal (N(0, I))",
    "local_encoder": "the local encoder q_l (Fig. 8): mlp (one transition, the paper's) or gru (a GRU over "
                     "the episode's transitions; its context batches are segments of consecutive steps, "
                     "README)",
    "local_segment": "gru only: steps per context segment, 1 to H (0: the episode length H); context_batch "
                     "rows are whole segments, the last one cut short",
    "mi_negatives": "vCLUB negatives: all_pairs or other_tasks (same-task pairs excluded)",
    "first_posterior_from_prior": "the first posterior episode of a draw samples z_g from the prior",
    "sample_global_embedding": "pi, Q and V see a z_g sample (true) or its [mean, var] (false, Fig. 10)",
    "sample_local_embedding": "pi, Q and V see a z_l sample (true) or its [mean, var] (false, Fig. 10)",
    "eval_every": "evaluate every this many epochs, and after the last",
    "checkpoint_every": "checkpoint every this many epochs, and after the last",
    "max_to_keep": "checkpoints kept in the run directory",
    "matmul_precision": "float32 matmul precision: highest (full float32, the default), high (TF32 on GPUs) or "
                        "default",
    "compute_dtype": "dtype of activations and matmul inputs: float32 (the default) or bfloat16; parameters, "
                     "optimiser states and each network's output layer (accumulated in float32, not rounded) stay "
                     "float32",
    "compute_dtype_scope": "which networks compute in compute_dtype, the others in float32: all (the default), "
                           "rl (the policy and the critics; the encoders, decoder and vCLUB net in float32) or "
                           "critics (Q and V only); needs compute_dtype=bfloat16 where not all; GLOBEX and PEARL",
    "pad_hidden_to": "speed only: round every MLP, policy and critic hidden width up to a multiple of this (e.g. "
                     "8: 300 -> 304), the extra units held at exactly zero, so the function learnt is the same; "
                     "0 (the default) = off; GLOBEX and PEARL (not the GRU encoder)",
    "gemm_reductions": "speed only: the dense layers' backward pass computes its sums over the batch rows (bias "
                       "gradients, 1-wide outputs' kernel gradients) as GEMMs, which XLA's GPU reductions are "
                       "slow at; the same parameters and sums, in another order; false (the default) = flax's "
                       "nn.Dense; GLOBEX and PEARL (the GRU encoder's cell stays flax's)",
    "fused_critics": "speed only: the critics' MLPs (Q1, Q2, V and the target V) run as fused Pallas kernels "
                     "(Triton on a GPU; an interpreter elsewhere, slow), one block of rows through every layer on "
                     "chip; the same parameters and function; needs compute_dtype=bfloat16 and rl_hidden widths, "
                     "padded, in multiples of 64 (pad_hidden_to=64); false (the default) = off; GLOBEX and PEARL",
    "paired_critics": "speed only: Q1 and Q2 run as one vmapped network over their stacked parameters (their "
                      "first layers one GEMM over the shared input, the later layers batched GEMMs), for larger "
                      "matmuls; the same parameters, function and gradients; false (the default) = two networks; "
                      "GLOBEX and PEARL, not with fused_critics",
    "paired_encoders": "speed only: GLOBEX's MLP encoders run together, q_g, q_l and q_l's prior on the context "
                       "rows as one vmapped network over their stacked parameters, and q_l on the RL rows' two "
                       "contexts as one apply, for fewer and larger matmuls; the same parameters and function; "
                       "false (the default) = each apply on its own; GLOBEX with local_encoder=mlp",
    "newton_loop": "speed only: the form of MJX's Newton (constraint solver) loop in the MuJoCo environments: "
                   "while (MJX's own while loop, the default) or fixed (a loop of the solver's `iterations` trips "
                   "that applies each trip where the while loop's condition holds: the same results, a trip "
                   "count known to XLA, so a GPU needs no host round trip per trip); the point robots have no "
                   "solver and take only while",
    "debug_nan_epoch": "tests only: poison a loss with NaN at this 0-based epoch (-1: never)",
    "debug_nan_loss": "tests only: the loss that debug_nan_epoch poisons",
    "kl_lambda": "MetaCURE: weight of its encoder's KL to N(0, I) (kl_lambda)",
    "intrinsic_weight": "MetaCURE family: weight w of the intrinsic reward in pi_e's reward r + w * r_int "
                        "(intrinsic_reward_weight)",
    "lr_decoder": "MetaCURE family: Adam learning rate of the belief-conditioned predictors D_r and D_s",
    "lr_oracle": "MetaCURE family: Adam learning rate of the task-oracle predictors B_r and B_s",
    "lr_policy_e": "MetaCURE family: Adam learning rate of the exploration policy pi_e",
    "explore_meta_episodes": "MetaCURE family: pi_e meta-episode pairs per draw (num_trajs); both of a pair run "
                             "from an empty context, as in MetaCURE's code, so a draw collects twice this many",
    "explore_init_meta_episodes": "MetaCURE family: pi_e meta-episodes per training task before training "
                                  "(num_trajs_init)",
    "extra_rl_steps": "MetaCURE family: pi steps per draw after posterior_steps, z from the posterior, RL buffer "
                      "only (num_extra_rl_steps_posterior)",
    "belief_every": "MetaCURE family: pi_e's belief is recomputed every this many steps of a collection "
                    "meta-episode, and at each episode start (rsample_rate)",
    "belief_every_eval": "MetaCURE family: the same at meta-test (rsample_rate_eval)",
    "consider_dynamics": "MetaCURE family: the intrinsic reward also scores next-state prediction (D_s, B_s; "
                         "MetaWorld's setting)",
    "encoder": "MetaCURE: its context encoder, snail (the cheetah's) or lstm (MetaWorld's)",
    "oracle": "MetaCURE family: task-oracle predictors, per_task (one network per training task, the cheetah's) "
              "or one_hot (one network on a one-hot task id, 64x3, MetaWorld's)",
    "pair_rl_with_context_rows": "MetaCURE family: true (MetaCURE's code) trains pi_e's critic and scores the "
                                 "intrinsic reward on random RL rows j with the beliefs at position j of an "
                                 "unrelated context sequence (b'_j of the sequence without its reset token); "
                                 "false on the context sequence's own transitions with the beliefs pi_e held "
                                 "before and after each",
}

# Fields that an algorithm's program never reads: sweeping one gives identical runs, setting one does nothing.
_METACURE_ONLY = ("kl_lambda", "intrinsic_weight", "lr_decoder", "lr_oracle", "lr_policy_e",
                  "explore_meta_episodes", "explore_init_meta_episodes", "extra_rl_steps", "belief_every",
                  "belief_every_eval", "consider_dynamics", "encoder", "oracle", "pair_rl_with_context_rows")
UNUSED_BY_ALGO: dict[str, tuple[str, ...]] = {
    "globex": _METACURE_ONLY,
    "pearl": ("beta_l", "c_trans", "c_mi", "lr_mi", "decoder_hidden", "club_hidden", "local_prior", "local_init",
              "local_encoder", "local_segment", "mi_negatives", "sample_local_embedding") + _METACURE_ONLY,
    "metacure": ("beta_g", "beta_l", "c_trans", "c_mi", "lr_mi", "decoder_hidden", "club_hidden", "local_prior",
                 "local_init", "local_encoder", "local_segment", "mi_negatives", "sample_global_embedding",
                 "sample_local_embedding", "use_next_obs_in_context"),
    "globex-metacure": ("kl_lambda", "encoder", "sample_global_embedding", "sample_local_embedding"),
}

LIST_FIELDS_HINT = "see python -m experiments.train --list-fields"


def field_table(env: str, algo: str, episode_length: int) -> str:
    """A markdown table of every config field: meaning, kind (traced or static) and each preset's value."""
    presets = {p: make_config(env, algo, p, episode_length=episode_length) for p in PRESETS}
    lines = [f"Config fields for --env {env} --algo {algo} (traced fields can be swept with --sweep; static "
             "fields shape the compiled program)", "",
             "| field | kind | " + " | ".join(presets) + " | meaning |",
             "|---|---|" + "---|" * len(presets) + "---|"]

    def show(v: Any) -> str:
        if isinstance(v, tuple):
            return ",".join(str(x) for x in v)
        return "unset" if v is None else str(v).lower() if isinstance(v, bool) else f"{v:g}" if isinstance(
            v, float) else str(v)

    for f in dataclasses.fields(Config):
        kind = "traced" if f.name in TRACED_FIELDS else "static"
        if f.name in UNUSED_BY_ALGO.get(algo, ()):
            kind += f", unused by {algo}"
        cells = [show(getattr(c, f.name)) for c in presets.values()]
        lines.append(f"| {f.name} | {kind} | " + " | ".join(cells) + f" | {FIELD_DOCS[f.name]} |")
    return "\n".join(lines)
