"""Random Lift/Can/Square/Transport poses about robosuite's reset, for comparing renderers on
states that move the arm, the fingers and the objects."""

from __future__ import annotations

import mujoco
import numpy as np


def random_states(m: mujoco.MjModel, d0: mujoco.MjData, n: int, seed: int) -> list[np.ndarray]:
    """n qpos vectors: robot hinges +-0.3 rad about `d0`, slide joints (fingers) uniform in
    their range, free bodies slid +-8 cm in x/y and turned about z (kept at their height)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = d0.qpos.copy()
        for j in range(m.njnt):
            adr = int(m.jnt_qposadr[j])
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
            jtype = int(m.jnt_type[j])
            if jtype == mujoco.mjtJoint.mjJNT_HINGE and name.startswith("robot"):
                q[adr] += rng.uniform(-0.3, 0.3)
                if m.jnt_limited[j]:
                    q[adr] = np.clip(q[adr], *m.jnt_range[j])
            elif jtype == mujoco.mjtJoint.mjJNT_SLIDE and m.jnt_limited[j]:
                q[adr] = rng.uniform(*m.jnt_range[j])
            elif jtype == mujoco.mjtJoint.mjJNT_FREE and np.all(np.abs(q[adr : adr + 3]) < 5.0):  # not parked
                q[adr : adr + 2] += rng.uniform(-0.08, 0.08, 2)
                yaw = np.zeros(4)
                mujoco.mju_axisAngle2Quat(yaw, np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi))
                quat = np.zeros(4)
                mujoco.mju_mulQuat(quat, yaw, q[adr + 3 : adr + 7])
                q[adr + 3 : adr + 7] = quat
        out.append(q)
    return out
