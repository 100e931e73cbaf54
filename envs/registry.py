"""Environments by name."""

from __future__ import annotations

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


def make_env(name: str) -> MetaEnv:
    return env_class(name)()
