"""Task logic against robosuite: success, reward and observations on shared states, placement.

Only kinematics are compiled here (state_from_flat, reset), never the physics step.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.sim import build
from gsrl_jax.sim.env import make_env

PORTED = list(build.PORT_PATCHES)
OBS_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_joint_pos", "object"]
TWO_ARM_KEYS = ["robot1_eef_pos", "robot1_eef_quat", "robot1_gripper_qpos", "robot1_joint_pos"]


@pytest.fixture(scope="module", params=PORTED)
def task_pair(request):
    task = request.param
    rs = build.make_robosuite_env(task)
    rs.reset()
    env = make_env(task)
    yield task, rs, env, jax.jit(env.state_from_flat)
    rs.close()


# The moved object's joint, and where it must go for success (robosuite world frame).
def _goal(task, sim):
    if task == "lift":
        adr = sim.model.get_joint_qpos_addr("cube_joint0")[0]
        return adr, sim.data.qpos[adr : adr + 3] + [0.0, 0.0, 0.2]
    if task == "can":
        adr = sim.model.get_joint_qpos_addr("Can_joint0")[0]
        return adr, np.array([0.1 + 0.0975, 0.28 + 0.1225, 0.85])  # quarter 3 of bin2
    if task == "square":
        adr = sim.model.get_joint_qpos_addr("SquareNut_joint0")[0]
        peg = sim.data.body_xpos[sim.model.body_name2id("peg1")]
        return adr, np.array([peg[0], peg[1], 0.83])
    raise AssertionError(task)


def _transport_states(rs, rng, n):
    """Payload on the target bin's floor and trash on the trash bin's floor, or not."""
    sim = rs.sim
    base = sim.get_state().flatten()
    states = []
    for i in range(n):
        flat = base.copy()
        qpos = flat[1 : 1 + sim.model.nq]
        qpos[:7] += rng.normal(0.0, 0.2, 7)
        for obj, bin_geom, lift in (("payload", "transport_target_bin_base", 0.012), ("trash", "transport_trash_bin_base", 0.02)):
            adr = sim.model.get_joint_qpos_addr(f"{obj}_joint0")[0]
            if i % 3:  # two thirds of the states put this object on its bin floor
                floor = sim.data.geom_xpos[sim.model.geom_name2id(bin_geom)]
                qpos[adr : adr + 3] = floor + [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), lift]
        states.append(flat)
    return states


def _perturbed_states(task, rs, rng, n):
    """robosuite states around its reset; every other one has the object at its goal."""
    if task == "transport":
        return _transport_states(rs, rng, n)
    sim = rs.sim
    base = sim.get_state().flatten()
    adr, goal = _goal(task, sim)
    states = []
    for i in range(n):
        flat = base.copy()
        qpos = flat[1 : 1 + sim.model.nq]
        qpos[:7] += rng.normal(0.0, 0.2, 7)
        start = qpos[adr : adr + 3].copy()
        qpos[adr : adr + 3] = (goal if i % 2 else start) + rng.uniform(-0.01, 0.01, 3)
        quat = rng.normal(size=4)
        qpos[adr + 3 : adr + 7] = quat / np.linalg.norm(quat)
        states.append(flat)
    return states


def test_success_reward_observations_match_robosuite(task_pair):
    task, rs, env, from_flat = task_pair
    rng = np.random.default_rng(0)
    n_success = 0
    for flat in _perturbed_states(task, rs, rng, 24):
        rs.sim.set_state_from_flattened(flat)
        rs.sim.forward()
        # twice: robosuite's relative-pose observables read the previous update's object pose
        rs._get_observations(force_update=True)
        expected_obs = rs._get_observations(force_update=True)
        expected_obs["object"] = expected_obs["object-state"]
        state = from_flat(jnp.asarray(flat, jnp.float32))
        success = bool(rs._check_success())
        n_success += success
        assert bool(state.success) == success
        assert float(state.reward) == pytest.approx(rs.reward(None), abs=1e-6)
        for key in OBS_KEYS + (TWO_ARM_KEYS if task == "transport" else []):
            np.testing.assert_allclose(np.asarray(state.obs[key]), expected_obs[key], atol=2e-5, err_msg=key)
        np.testing.assert_allclose(np.asarray(env.flat_state(state)), flat, atol=1e-6)
    assert 0 < n_success < 24  # both outcomes were checked


def test_flat_state_rejects_wrong_size(task_pair):
    _, _, env, _ = task_pair
    with pytest.raises(ValueError, match="expected 1 \\+ nq \\+ nv"):
        env.state_from_flat(jnp.zeros(3))


def test_reset_distribution_matches_robosuite_samplers(task_pair):
    task, rs, env, _ = task_pair
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 256))
    qpos = np.asarray(states.data.qpos)
    meta = env.meta
    for i, robot in enumerate(env.robots):
        noise = qpos[:, robot.arm_qpos] - np.array(meta["init_qpos"][i])
        assert 0.015 < noise.std() < 0.025  # robosuite "default" initialization noise, 0.02 rad
        grip = np.broadcast_to(meta["gripper_init_qpos"][i], (256, 2))
        np.testing.assert_allclose(qpos[:, robot.gripper_qpos], grip, atol=1e-6)
    assert not np.asarray(states.success).any()
    assert (np.asarray(states.info["step"]) == 0).all()
    if task == "can":
        adr = rs.sim.model.get_joint_qpos_addr("Can_joint0")[0]
        can = qpos[:, adr : adr + 7]
        r = meta["objects"]["Can"]["horizontal_radius"]
        lo = np.array([0.1 - 0.145 + r, -0.25 - 0.195 + r])
        assert (can[:, :2] >= lo - 1e-6).all() and (can[:, :2] <= lo + 2 * np.array([0.145 - r, 0.195 - r]) + 1e-6).all()
        assert can[:, 0].std() > 0.03 and can[:, 1].std() > 0.05
        for other in ("Milk", "Bread", "Cereal"):
            adr = rs.sim.model.get_joint_qpos_addr(f"{other}_joint0")[0]
            np.testing.assert_allclose(qpos[:, adr : adr + 3], 10.0)  # parked as clear_objects does
    if task == "square":
        adr = rs.sim.model.get_joint_qpos_addr("SquareNut_joint0")[0]
        nut = qpos[:, adr : adr + 3]
        assert (nut[:, 0] >= -0.115 - 1e-6).all() and (nut[:, 0] <= -0.11 + 1e-6).all()
        assert (nut[:, 1] >= 0.11 - 1e-6).all() and (nut[:, 1] <= 0.225 + 1e-6).all()
    if task == "transport":
        # lid on the start bin, payload in it, trash in the target bin (robosuite _reset_internal)
        adr = {k: rs.sim.model.get_joint_qpos_addr(j)[0] for k, j in [
            ("start", "transport_start_bin_joint0"), ("lid", "transport_start_bin_lid_joint0"),
            ("payload", "payload_joint0"), ("target", "transport_target_bin_joint0"), ("trash", "trash_joint0")]}
        xy = lambda k: qpos[:, adr[k] : adr[k] + 2]
        np.testing.assert_allclose(xy("lid"), xy("start"), atol=1e-6)
        np.testing.assert_allclose(xy("payload"), xy("start"), atol=1e-6)
        np.testing.assert_allclose(xy("trash"), xy("target"), atol=1e-6)
        assert np.abs(xy("start") - [0.2, -0.45]).max() <= 0.005 + 1e-6
        assert np.abs(xy("target") - [-0.2, 0.45]).max() <= 0.005 + 1e-6
        adr_tb = rs.sim.model.get_joint_qpos_addr("transport_trash_bin_joint0")[0]
        assert np.abs(qpos[:, adr_tb : adr_tb + 2] - [0.2, 0.45]).max() <= 0.005 + 1e-6
        # payload orientation: robosuite's draws lie on our sampler's one-parameter family
        from gsrl_jax.sim.tasks import common

        from gsrl_jax.sim.tasks.transport import HAMMER_INIT_QUATS

        grid = np.linspace(np.pi / 3, 2 * np.pi / 3, 51)
        family = np.stack([
            np.asarray(common.robosuite_quat_multiply(common.z_rotation_quat(a, "y"), jnp.asarray(init)))
            for init in HAMMER_INIT_QUATS for a in grid
        ])
        ours = qpos[:, adr["payload"] + 3 : adr["payload"] + 7]
        assert np.abs(ours[:, None, :] - family[None]).sum(-1).min(axis=1).max() < 0.05
        for seed in range(6):
            np.random.seed(seed)
            rs.reset()
            q = rs.sim.data.qpos[adr["payload"] + 3 : adr["payload"] + 7]
            assert np.abs(family - q).sum(-1).min() < 0.05
    if task == "lift":
        adr = rs.sim.model.get_joint_qpos_addr("cube_joint0")[0]
        cube = qpos[:, adr : adr + 7]
        assert np.abs(cube[:, :2]).max() <= 0.03 and np.abs(cube[:, :2]).max() > 0.025
        half = -meta["objects"]["cube"]["bottom_offset"][2]
        np.testing.assert_allclose(cube[:, 2], 0.8 + 0.01 + half, atol=1e-6)
        # z-axis rotations only, angles spread over the full circle
        np.testing.assert_allclose(cube[:, 4:6], 0.0, atol=1e-7)
        angles = 2 * np.arctan2(cube[:, 6], cube[:, 3]) % (2 * np.pi)
        assert angles.min() < 0.3 and angles.max() > 2 * np.pi - 0.3


def test_colliding_shapes_are_robosuites(task_pair):
    """Every geom the port keeps in collision has robosuite's shape: same type and size, except the
    cylinders MJX cannot pair (build.CYLINDERS_TO_BOXES), and for meshes the same convex hull
    (a hull cap once set the can down 2.5 mm off robosuite's pose)."""
    import mujoco

    task, rs, env, _ = task_pair
    ours, theirs = env.mj_model, rs.sim.model._model
    boxed = set(build.CYLINDERS_TO_BOXES[task])
    checked_meshes = 0
    for g in range(ours.ngeom):
        name = mujoco.mj_id2name(ours, mujoco.mjtObj.mjOBJ_GEOM, g)
        if not name or not (ours.geom_contype[g] or ours.geom_conaffinity[g]) or name in boxed:
            continue
        t = mujoco.mj_name2id(theirs, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert t >= 0, name
        assert ours.geom_type[g] == theirs.geom_type[t], name
        np.testing.assert_allclose(ours.geom_size[g], theirs.geom_size[t], err_msg=name)
        if ours.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            m_ours, m_theirs = ours.geom_dataid[g], theirs.geom_dataid[t]
            hull = [int(m.mesh_graph[m.mesh_graphadr[i]]) for m, i in ((ours, m_ours), (theirs, m_theirs))]
            assert hull[0] == hull[1], f"{name}: hull of {hull[0]} vertices, robosuite's {hull[1]}"
            checked_meshes += 1
    assert checked_meshes > 0  # the gripper's finger meshes at least


def _geom_label(m, g: int) -> str:
    """The geom's name, or build's "@body[i]" label (its i-th colliding geom) when unnamed."""
    import mujoco

    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    if name:
        return name
    body = m.geom_bodyid[g]
    start, count = m.body_geomadr[body], m.body_geomnum[body]
    colliding = [x for x in range(start, start + count) if m.geom_contype[x] or m.geom_conaffinity[x]]
    return f"@{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body)}[{colliding.index(g)}]"


def _colliding_pairs(m) -> set[frozenset]:
    """Geom label pairs MuJoCo's collision filter lets through: a contype/conaffinity bit in
    common, not on one welded body, not parent and child, not an <exclude>d body pair."""
    import itertools

    excluded = set(m.exclude_signature)
    live = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    pairs = set()
    for g1, g2 in itertools.combinations(live, 2):
        if not (m.geom_contype[g1] & m.geom_conaffinity[g2] or m.geom_contype[g2] & m.geom_conaffinity[g1]):
            continue
        b1, b2 = sorted((int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])))
        w1, w2 = m.body_weldid[b1], m.body_weldid[b2]
        if w1 == w2 or (b1 << 16) + b2 in excluded:
            continue
        p1, p2 = m.body_weldid[m.body_parentid[w1]], m.body_weldid[m.body_parentid[w2]]
        if w1 and w2 and (w1 == p2 or w2 == p1):
            continue
        pairs.add(frozenset((_geom_label(m, g1), _geom_label(m, g2))))
    return pairs


def test_kept_geoms_collide_as_in_robosuite(task_pair):
    """The port adds no collision robosuite lacks, and every robosuite collision between two
    geoms the port keeps is there too, unless its bodies cannot meet (PortPatch.unreachable), are
    one hand's own or a palm and the other hand (build.hand_excludes) or its category pair is one
    of build.DROPPED_PAIRS.
    Builds <= 11 failed this: the gripper passed through Can's and Transport's bin walls; build
    12 failed it for Transport's two hands."""
    import mujoco

    task, rs, env, _ = task_pair
    ours, theirs = env.mj_model, rs.sim.model._model
    patches = env.meta["patches"]
    kept = patches["kept"]
    port, robosuite = _colliding_pairs(ours), _colliding_pairs(theirs)
    assert port and port <= robosuite, sorted(map(sorted, port - robosuite))[:5]
    unreachable = {frozenset(pair) for key in ("excluded_body_pairs", "own_hand_body_pairs", "palm_other_hand_body_pairs")
                   for pair in patches[key]}
    body_of = {_geom_label(ours, g): mujoco.mj_id2name(ours, mujoco.mjtObj.mjOBJ_BODY, ours.geom_bodyid[g])
               for g in range(ours.ngeom) if ours.geom_contype[g] or ours.geom_conaffinity[g]}
    missing = [
        sorted(pair) for pair in robosuite - port
        if all(label in kept for label in pair)
        and frozenset(body_of[label] for label in pair) not in unreachable
        and frozenset(kept[label] for label in pair) not in build.DROPPED_PAIRS
    ]
    assert not missing, f"{task}: {len(missing)} robosuite collisions missing, e.g. {missing[:3]}"
    hands = [sorted({label.split("_")[0] for label in pair}) for pair in port
             if all(kept.get(label) in build.HAND_CATEGORIES for label in pair)]
    # no hand touches itself; Transport's fingers and pads touch the other hand's: 4 x 4 geoms
    # but the 2 x 2 finger-mesh pairs, which robosuite's contype 0 leaves out; palms are dropped
    assert all(len(h) == 2 for h in hands), hands[:3]
    assert len(hands) == (12 if task == "transport" else 0)
    assert not [p for p in port if any(re.fullmatch(build._PALM_GEOM, g) for g in p) and
                all(kept.get(g) in build.HAND_CATEGORIES for g in p)]
