"""The native Meta-World reference of tests/test_metaworld.py, run by the metaworld virtualenv's python
(scripts/metaworld_venv.sh), never the project's: it imports only numpy and metaworld.

    python metaworld_native_worker.py IN.npz OUT.npz

IN holds `env` (reach-v3 or reach-wall-v3), `rand_vecs` [n, 6] (object position, goal: ML1's task vectors)
and `actions` [n, T, 4]. Each episode sets its task as ML1 does (goal unobserved), resets, and steps its T
actions. OUT holds `obs` [n, T + 1, 39] (the reset's first), `reward` and `success` [n, T], `tcp` [n, T + 1, 3]
(the fingers' centre) and `qpos` [n, T + 1, nq], and the versions used.
"""

from __future__ import annotations

import pickle
import sys
from importlib import metadata

import numpy as np


def main(src: str, dst: str) -> None:
    import metaworld
    from metaworld.types import Task

    inp = np.load(src)
    name = str(inp["env"])
    cls = metaworld.env_dict.ALL_V3_ENVIRONMENTS[name]
    env = cls()
    env.max_path_length = inp["actions"].shape[1]
    obs, rew, suc, tcp, qpos = [], [], [], [], []
    for rand_vec, actions in zip(inp["rand_vecs"], inp["actions"]):
        env.set_task(Task(env_name=name, data=pickle.dumps(dict(
            env_cls=cls, rand_vec=np.asarray(rand_vec, np.float64), partially_observable=True))))
        o, _ = env.reset()
        ep_obs, ep_rew, ep_suc, ep_tcp, ep_qpos = [o], [], [], [env.tcp_center.copy()], [env.data.qpos.copy()]
        for a in actions:
            o, r, _, _, info = env.step(np.asarray(a, np.float64))
            ep_obs.append(o)
            ep_rew.append(r)
            ep_suc.append(info["success"])
            ep_tcp.append(env.tcp_center.copy())
            ep_qpos.append(env.data.qpos.copy())
        obs.append(ep_obs), rew.append(ep_rew), suc.append(ep_suc), tcp.append(ep_tcp), qpos.append(ep_qpos)
    versions = ", ".join(f"{n} {metadata.version(n)}" for n in ("metaworld", "mujoco", "gymnasium", "scipy"))
    np.savez(dst, obs=np.asarray(obs), reward=np.asarray(rew, np.float64), success=np.asarray(suc, bool),
             tcp=np.asarray(tcp), qpos=np.asarray(qpos), versions=versions)


if __name__ == "__main__":
    main(*sys.argv[1:3])
