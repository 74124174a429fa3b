"""Objects stay at rest after reset in MJX, as in MuJoCo C on the same model (Transport, Square).

Regressions for MJX's float32 Newton solver with robosuite's elliptic friction cone (impratio 20),
which MuJoCo C (float64) does not show on the same model:
- Transport: it spun the hammer up within 10 substeps of reset (it rests wedged between the
  start bin's wall and floor) and threw it, the lid and the bin off by up to 2 m;
- Square: the nut (five condim-4 boxes) turned 40-177 degrees and slid 13-22 mm on the table in
  40 control steps with nothing touching it, which failed the expert 5 times in 8.
Both tasks use the pyramidal cone now (build.PortPatch.pyramidal_cone). The check runs on the
task's own patched model (build.patch_spec on robosuite's MJCF) with the robots taken out, so
that MJX compiles in about a minute; the robots touch none of these objects at rest.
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


TASKS = ["transport", "square"]
# robosuite's sampler drops the square nut from 6 cm (z 0.89 -> 0.83); a flat box landing flat
# is an impact whose outcome no two solvers share, so the rest check starts after it
SETTLE_FIRST = {"square": 250}


def _objects_only_model(task: str) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_string(build.robosuite_xml(task))
    build.patch_spec(spec, task)
    for element in [*spec.actuators, *spec.sensors, *spec.equalities, *spec.excludes]:
        spec.delete(element)
    for body in list(spec.worldbody.bodies):
        if body.name.startswith(("robot", "fixed_mount", "left_eef_target", "right_eef_target")):
            spec.delete(body)
    return spec.compile()


def _free_joints(m):
    return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j): int(m.jnt_qposadr[j])
            for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE}


def _angle_deg(q1, q2):
    """Rotation angle between unit quaternions (w, x, y, z), rows of (..., 4)."""
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return np.rad2deg(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


@pytest.fixture(scope="module", params=TASKS)
def rest_trajectories(request):
    task = request.param
    full, meta = build.load_model(task)
    m = _objects_only_model(task)
    joints = _free_joints(m)
    assert set(joints) == set(_free_joints(full))  # every object is kept
    # placements from the port's own sampler (robosuite's distribution), on the full model's qpos
    place = jax.jit(jax.vmap(lambda k: make_task(task, full, meta).place(k, jnp.asarray(full.qpos0))))
    full_qpos = np.asarray(place(jax.random.split(jax.random.PRNGKey(3), N_RESETS)), np.float64)
    full_adr = _free_joints(full)
    qpos0 = np.zeros((N_RESETS, m.nq))
    for name, adr in joints.items():
        qpos0[:, adr : adr + 7] = full_qpos[:, full_adr[name] : full_adr[name] + 7]

    if task in SETTLE_FIRST:  # start both from MuJoCo C's landed state
        for q in qpos0:
            d = mujoco.MjData(m)
            d.qpos[:] = q
            for _ in range(SETTLE_FIRST[task]):
                mujoco.mj_step(m, d)
            q[:] = d.qpos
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
    return task, joints, qpos0, np.array(reference), ours


def test_objects_stay_at_rest_like_mujoco_c(rest_trajectories):
    task, joints, qpos0, reference, ours = rest_trajectories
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
        # the Square nut slid only millimetres in 1 s but turned by tens of degrees
        rot = slice(adr + 3, adr + 7)
        turn_c = _angle_deg(reference[:, rot], qpos0[:, rot])
        turn_mjx = _angle_deg(ours[:, rot], reference[:, rot])
        assert turn_c.max() < 2.0, (task, name, turn_c)
        assert turn_mjx.max() < 1.0, (task, name, turn_mjx)
