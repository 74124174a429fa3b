"""Transport's objects stay at rest after reset in MJX, as in MuJoCo C on the same model.

Regression for the hammer blow-up: with robosuite's elliptic friction cone (impratio 20), MJX's
float32 Newton solver spun the hammer up within 10 substeps of reset (it rests wedged between
the start bin's wall and floor) and threw it, the lid and the bin off by up to 2 m, while
MuJoCo C stayed at rest. The check runs on the task's own patched model (build.patch_spec on
robosuite's MJCF) with the two robots taken out, so that MJX compiles in about a minute; the
robots touch none of these objects at rest.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from gsrl_jax.sim import build
from gsrl_jax.sim.env import quiet_convex_collision
from gsrl_jax.sim.tasks import make_task

SUBSTEPS = 500  # 1 s of physics (20 control steps)
N_RESETS = 3


def _objects_only_model() -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_string(build.robosuite_xml("transport"))
    build.patch_spec(spec, "transport")
    for element in [*spec.actuators, *spec.sensors, *spec.equalities, *spec.excludes]:
        spec.delete(element)
    for body in list(spec.worldbody.bodies):
        if body.name.startswith(("robot", "fixed_mount", "left_eef_target", "right_eef_target")):
            spec.delete(body)
    return spec.compile()


def _free_joints(m):
    return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j): int(m.jnt_qposadr[j])
            for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE}


@pytest.fixture(scope="module")
def rest_trajectories():
    full, meta = build.load_model("transport")
    m = _objects_only_model()
    joints = _free_joints(m)
    assert set(joints) == set(_free_joints(full))  # every object is kept
    # placements from the port's own sampler (robosuite's distribution), on the full model's qpos
    place = jax.jit(jax.vmap(lambda k: make_task("transport", full, meta).place(k, jnp.asarray(full.qpos0))))
    full_qpos = np.asarray(place(jax.random.split(jax.random.PRNGKey(3), N_RESETS)), np.float64)
    full_adr = _free_joints(full)
    qpos0 = np.zeros((N_RESETS, m.nq))
    for name, adr in joints.items():
        qpos0[:, adr : adr + 7] = full_qpos[:, full_adr[name] : full_adr[name] + 7]

    reference = []
    for q in qpos0:  # MuJoCo C, float64
        d = mujoco.MjData(m)
        d.qpos[:] = q
        for _ in range(SUBSTEPS):
            mujoco.mj_step(m, d)
        reference.append(d.qpos.copy())

    mx = mjx.put_model(m)

    def rollout(q):
        d = mjx.make_data(m).replace(qpos=q)
        return jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None, length=SUBSTEPS)[0].qpos

    with quiet_convex_collision():
        ours = np.asarray(jax.jit(jax.vmap(rollout))(jnp.asarray(qpos0, jnp.float32)))
    return joints, qpos0, np.array(reference), ours


def test_objects_stay_at_rest_like_mujoco_c(rest_trajectories):
    joints, qpos0, reference, ours = rest_trajectories
    assert np.isfinite(ours).all()
    for name, adr in joints.items():
        pos = slice(adr, adr + 3)
        drift_c = np.linalg.norm(reference[:, pos] - qpos0[:, pos], axis=-1)
        drift_mjx = np.linalg.norm(ours[:, pos] - qpos0[:, pos], axis=-1)
        gap = np.linalg.norm(ours[:, pos] - reference[:, pos], axis=-1)
        # settling onto the tables moves things ~1-2 mm (placements start 1 mm above, with
        # robosuite's own initial overlaps); a blow-up moves them by centimetres to metres
        assert drift_c.max() < 0.01, (name, drift_c)
        assert drift_mjx.max() < 0.01, (name, drift_mjx)
        assert gap.max() < 0.005, (name, gap)
