"""The installed MuJoCo stack matches the lock, and it steps an MJX model.

mujoco-mjx reads MjModel fields that change between mujoco releases (mujoco 4.1 dropped `geom_solmix`, which
mujoco-mjx 3.17 reads), so an untested pair fails at the first model it builds. This test builds and steps one,
and on failure names the installed versions beside the locked ones.
"""

from __future__ import annotations

import os
from importlib import metadata

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STACK = ("mujoco", "mujoco-core", "mujoco-mjx")


def locked_versions(path: str = os.path.join(ROOT, "constraints.txt")) -> dict[str, str]:
    pins = {}
    for line in open(path):
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, _, version = line.partition("==")
            pins[name.strip().lower().replace("_", "-")] = version.strip()
    return pins


def installed_versions() -> dict[str, str | None]:
    out = {}
    for name in STACK:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def stack_report() -> str:
    locked, installed = locked_versions(), installed_versions()
    return "; ".join(f"{n} installed {installed[n]}, locked {locked.get(n)}" for n in STACK)


def test_the_lock_pins_the_mujoco_stack():
    locked = locked_versions()
    assert all(name in locked for name in STACK), f"constraints.txt must pin {STACK}: {stack_report()}"


def test_one_mjx_model_steps_with_the_installed_mujoco_stack():
    try:
        import jax
        import mujoco
        from mujoco import mjx

        from envs.mjx_base import asset_path

        m = mujoco.MjModel.from_xml_path(asset_path("half_cheetah.xml"))
        mx = mjx.put_model(m, impl="jax")
        d = mjx.make_data(mx, impl="jax").replace(ctrl=np.full(m.nu, 0.5, np.float32))
        d = jax.jit(mjx.step)(mx, d)
        qpos = np.asarray(d.qpos)
    except Exception as e:  # noqa: BLE001 - any failure of the stack is reported with its versions
        raise AssertionError(f"MJX could not step half_cheetah.xml ({type(e).__name__}: {e}); {stack_report()}") from e
    assert qpos.shape == (m.nq,) and np.all(np.isfinite(qpos)), stack_report()
    # One step at a fixed non-zero ctrl from rest moves the joints: the physics ran, not a copy of qpos0.
    assert np.max(np.abs(qpos - m.qpos0)) > 0, stack_report()
    installed, locked = installed_versions(), locked_versions()
    assert installed == {n: locked[n] for n in STACK}, f"the MuJoCo stack is not the locked one: {stack_report()}"
