"""Environments by name."""

from __future__ import annotations

import dataclasses
import importlib

from envs.base import MetaEnv

# name -> "module:Class"; MJX modules import lazily so the point robots need no MuJoCo compile.
_ENVS: dict[str, str] = {
    "point-robot": "envs.point_robot:PointRobot",
    "point-robot-xy": "envs.point_robot:PointRobotXY",  # point-robot observing (x, y) only
    "sparse-point-robot": "envs.point_robot:SparsePointRobot",
    "point-robot-oracle": "envs.point_robot:OraclePointRobot",  # diagnostic: goal in the obs
    "cheetah-vel": "envs.cheetah:CheetahVel",
    "cheetah-dir": "envs.cheetah:CheetahDir",
    "cheetah-vel-sparse": "envs.cheetah:CheetahVelSparse",
    "ant-dir": "envs.ant:AntDir",
    "humanoid-dir": "envs.humanoid:HumanoidDir",
    "hopper-rand-params": "envs.rand_params:HopperRandParams",
    "walker-rand-params": "envs.rand_params:WalkerRandParams",
    # Meta-World's ML1 tasks; -sparse: MetaCURE's reward, paid only on success
    "reach": "envs.metaworld:SawyerReach",
    "reach-sparse": "envs.metaworld:SawyerReachSparse",
    "reach-wall": "envs.metaworld:SawyerReachWall",
    "reach-wall-sparse": "envs.metaworld:SawyerReachWallSparse",
}


def register(name: str, target: str) -> None:
    _ENVS[name] = target


def env_names() -> list[str]:
    return sorted(_ENVS)


def env_class(name: str) -> type[MetaEnv]:
    if name not in _ENVS:
        raise ValueError(f"env: unknown environment {name!r}; allowed: {', '.join(env_names())}")
    module, cls = _ENVS[name].split(":")
    return getattr(importlib.import_module(module), cls)


NEWTON_LOOPS = ("while", "fixed")


def no_solver_refusal(name: str) -> str:
    """Why newton_loop=fixed is refused for `name`, an environment without a MuJoCo constraint solver."""
    return (f"{name} has no MuJoCo constraint solver (it is pure JAX); newton_loop=fixed applies to the MuJoCo "
            "environments only, leave it while")


def make_env(name: str, newton_loop: str = "while") -> MetaEnv:
    """The environment of that name. newton_loop (config field `newton_loop`): the form of MJX's Newton loop,
    `while` (MJX's own, the default) or `fixed` (a loop of the solver's `iterations` trips with the same results;
    envs/mjx_base.py), for the MuJoCo environments only."""
    cls = env_class(name)
    if newton_loop not in NEWTON_LOOPS:
        raise ValueError(f"newton_loop: expected one of {', '.join(NEWTON_LOOPS)}, got {newton_loop!r}")
    if newton_loop == "while":
        return cls()
    solver = getattr(cls, "default_solver", None)
    if solver is None:
        raise ValueError(f"newton_loop: {no_solver_refusal(name)}")
    return cls(solver=dataclasses.replace(solver, newton_loop=newton_loop))
