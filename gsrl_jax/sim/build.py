"""robosuite 1.5.1 task -> MJX-ready MjModel, cached on disk.

robosuite writes the MJCF (robot, gripper, arena, objects, cameras) and we keep it as it is,
except for collision properties and solver options, because robosuite's full model neither
loads in MJX (cylinder-box/mesh pairs are unsupported) nor runs fast (every link mesh collides
with everything). The changes, all made here and nowhere else (visual geoms, materials,
cameras, masses, joints and actuators are untouched):

  1. Collision filtering by category (`PARTNERS`). Every geom robosuite makes collidable is put
     in one of the task's categories; anything not listed (the arm link meshes, the mount's
     pedestal cylinder, controller box and feet, parked objects) leaves collision.
     contype/conaffinity encode which categories may touch, so MJX's static pair list holds
     only those pairs. Contact parameters (friction, solref, solimp, condim) stay robosuite's,
     mixed per pair by MuJoCo exactly as in robosuite. The category pairs robosuite collides
     and the port does not are listed, with the reason, in `DROPPED_PAIRS`.
  2. Colliding cylinders MJX cannot pair with boxes/meshes become boxes with the same
     half-extents (`CYLINDERS_TO_BOXES`: Square's round peg, the hammer's neck and face).
  3. Colliding object meshes keep MuJoCo's full convex hull unless `OBJECT_MAX_HULL_VERT` caps it
     (it does not: a cap of 64 moves the can off robosuite's pose; BENCHMARKS, "Can's collision hull").
  4. Objects robosuite parks far away in single-object modes (Can: milk, bread, cereal;
     Square: round nut) are out of collision and gravity-compensated, so they stay parked.
  5. Body pairs that cannot meet in the task are excluded (`PortPatch.unreachable`, Transport),
     and so are the bodies of one hand among themselves and a palm against the other hand
     (`hand_excludes`); the fingers and pads of two hands collide.
  6. Solver: `SOLVER_ITERATIONS` Newton iterations and `LS_ITERATIONS` line-search steps
     instead of robosuite's 100/50; same timestep (2 ms), Euler, impratio 20, and robosuite's
     elliptic cone except where `PortPatch.pyramidal_cone` says why not (Transport, Square).

Bodies that robosuite moves in its compiled model at reset (PickPlace's bins and visual target
objects) take their poses from robosuite's live model. Building needs robosuite (seconds); the
result is cached under cache_dir("models"), keyed by the robosuite and mujoco versions and
`BUILD_VERSION`, so later runs load the binary model without importing robosuite.
"""

from __future__ import annotations

import dataclasses
import json
import re
from importlib import metadata
from pathlib import Path

import mujoco
import numpy as np

from gsrl_jax.io_utils import atomic_path, atomic_write_text, cache_dir
from gsrl_jax.sim.specs import TASK_SPECS, TASKS, task_spec

ROBOSUITE_VERSION = "1.5.1"  # the robosuite the tasks are ported from

# Bump when any patch below changes, so stale cached models are rebuilt.
BUILD_VERSION = 13

# Solver iterations for MJX (robosuite: 100 / 50). 10 keep the port within the trajectory
# cross-checks against robosuite (BENCHMARKS.md, sim).
SOLVER_ITERATIONS = 10
LS_ITERATIONS = 10

# Which collision categories touch (symmetric); anything not in a category is out of collision
# (arm links, mount, pedestal).
PARTNERS = {
    "ground": {"object"},
    "static": {"object", "gripper", "finger", "lid", "container"},  # tables, bin floors, pegs
    # Build 12: the gripper collides with bin walls, as in robosuite (builds <= 11 let it pass
    # through them). Cost: Can 112 -> 312 contact slots, 1.7x the CPU physics step at B=8.
    "wall": {"object", "lid", "gripper", "finger"},  # bin walls
    "container": {"static", "object", "gripper", "finger", "lid"},  # floors of Transport's free bins
    "object": {"ground", "static", "wall", "container", "object", "gripper", "finger", "lid"},
    # Build 13: the two hands of Transport collide, as in robosuite, where the palm and pads are
    # contype 1 / conaffinity 1 and the finger meshes 0 / 1 (so finger meets no finger). Each
    # hand's own bodies, and a palm and the other hand, are <exclude>d (`hand_excludes`).
    "gripper": {"static", "container", "object", "lid", "wall", "gripper", "finger"},  # palm, pads
    "finger": {"static", "container", "object", "lid", "wall", "gripper"},  # finger meshes
    "lid": {"static", "wall", "container", "object", "gripper", "finger"},
}

# Category pairs whose geoms robosuite collides but the port does not, and why. Every other pair
# of kept geoms collides as in robosuite (tests/test_sim_tasks.py checks both directions).
DROPPED_PAIRS: dict[frozenset, str] = {
    frozenset({"gripper", "ground"}): "the floor is 0.8 m below the table top, under the table",
    frozenset({"finger", "ground"}): "the floor is 0.8 m below the table top, under the table",
    # Transport's free bins stand on the tables through their floors ("container" x "static")
    # and are placed apart; the task never tips them or brings two together.
    frozenset({"wall"}): "Transport bins never meet",
    frozenset({"wall", "static"}): "Transport bins stand on their floors",
    frozenset({"wall", "ground"}): "Transport bins stand on the tables",
    frozenset({"wall", "container"}): "Transport bins never meet",
    frozenset({"container"}): "Transport bins never meet",
    frozenset({"container", "ground"}): "Transport bins stand on the tables",
    frozenset({"lid", "ground"}): "the Transport lid is set down on the table",
}
_BIT = {name: 1 << i for i, name in enumerate(PARTNERS)}


def category_bits(category: str) -> tuple[int, int]:
    """(contype, conaffinity): own bit, and the bits of every partner category."""
    affinity = 0
    for partner in PARTNERS[category]:
        affinity |= _BIT[partner]
    return _BIT[category], affinity


# None: colliding object meshes keep MuJoCo's full convex hull, the shape robosuite collides
# with (only the can is a colliding mesh; its hull has 96 vertices). An int caps the hull for
# speed. Build 9 capped it at 64, which set the can down 2.5 mm off robosuite's pose at reset
# (full hull: 0.01 mm) and doubled the scripted cross-check's divergence; the full hull costs
# 10-17% per CPU step at B=8 (BENCHMARKS.md, sim).
OBJECT_MAX_HULL_VERT: int | None = None

# Why a palm does not collide with the other hand (Transport), measured on the 2-core CPU
# (BENCHMARKS.md, sim, "Transport's two hands"): its 9 mesh pairs per palm cost 1.5x the
# Transport physics step (B=4), while fingers and pads across hands cost nothing measurable; in
# robosuite itself the expert's two hands never touched (8 episodes, contacts at every control step).
_PALM_GEOM = r"gripper\d_right_hand_collision"
# The collision categories of a hand's geoms (palm and pads; finger meshes).
HAND_CATEGORIES = ("gripper", "finger")
# Gripper collision geoms robosuite's Panda gripper defines (finger meshes, fingertip pads, hand).
_GRIPPER_GEOMS = {"gripper": [r"gripper\d_right_(hand|finger1_pad|finger2_pad)_collision"],
                  "finger": [r"gripper\d_right_(finger1|finger2)_collision"]}

@dataclasses.dataclass(frozen=True)
class PortPatch:
    """Which of robosuite's geoms collide in the port, and the solver changes (the task's
    robosuite facts, cameras and horizon are `specs.TASK_SPECS`)."""

    collision: dict[str, list[str]]  # category -> regexes over geom names, or "@" + body name regex
    # bodies robosuite parks out of the scene (single-object modes): out of collision and
    # gravity-compensated, so that they stay parked instead of falling forever
    parked_bodies: tuple[str, ...] = ()
    # False keeps robosuite's friction cone (elliptic, impratio 20); True: pyramidal, same impratio
    pyramidal_cone: bool = False
    # (body regex, body regex) pairs that cannot meet in the task: <exclude>d, so MJX's static
    # pair list drops them (no effect on the physics, only on the work per step)
    unreachable: tuple[tuple[str, str], ...] = ()
    extra_kwargs: dict = dataclasses.field(default_factory=dict)  # more robosuite.make kwargs


PORT_PATCHES: dict[str, PortPatch] = {
    "lift": PortPatch(
        collision={
            "ground": ["floor"],
            "static": ["table_collision"],
            "object": ["cube_g0"],
            **_GRIPPER_GEOMS,
        },
    ),
    "can": PortPatch(
        collision={
            "ground": ["floor"],
            "static": ["@bin1[0]", "@bin2[0]"],  # bin floors (unnamed; first colliding geom)
            "wall": ["@bin1", "@bin2"],
            "object": ["Can_g0"],
            **_GRIPPER_GEOMS,
        },
        # single_object_mode=2 parks the milk, bread and cereal at (10, 10, 10)
        parked_bodies=("Milk_main", "Bread_main", "Cereal_main"),
    ),
    "square": PortPatch(
        collision={
            "ground": ["floor"],
            "static": ["table_collision", "@peg1", "@peg2"],
            "object": [r"SquareNut_g\d"],
            **_GRIPPER_GEOMS,
        },
        parked_bodies=("RoundNut_main",),  # single_object_mode=2 parks the round nut
        # With the elliptic cone MJX's float32 solver turned the resting nut (five condim-4
        # boxes) by 40-177 degrees and slid it 13-22 mm (one 5.6 m) in 40 control steps,
        # untouched, and the robot-free model went NaN; MuJoCo C on the same model, and the pyramidal cone in MJX,
        # keep it still (tests/test_sim_objects_rest.py, BENCHMARKS.md "Square's friction cone").
        pyramidal_cone=True,
    ),
    "transport": PortPatch(
        collision={
            "ground": ["floor"],
            "static": ["table0_collision", "table1_collision"],
            "object": [r"payload_(handle|head|neck|face|claw)", "trash_g0"],
            "container": [r"transport_(start|target|trash)_bin_base"],
            "wall": [r"transport_(start|target|trash)_bin_wall\d"],
            "lid": [r"transport_start_bin_lid_(top|handle)"],
            **_GRIPPER_GEOMS,
        },
        # MJX's float32 Newton solver with robosuite's elliptic cone (impratio 20) blows the
        # hammer up within 10 substeps of reset (wedged between bin wall and floor), while the
        # same model is stable in float64 or with the pyramidal cone; the elliptic Hessian is
        # also dense in the constraint rows (nefc^2), the pyramidal one is not.
        pyramidal_cone=True,
        # the opposed Pandas stand at y = -+0.81 and reach about 1 m (arm 0.85 m + hand): robot 0
        # never gets to table 1 (y >= 0.3) nor robot 1 to table 0; the trash and the trash and
        # target bins stay on table 1, the start bin and its lid on table 0 (only the hammer
        # crosses). 295 -> 222 geom pairs.
        unreachable=(
            (r"gripper0_.*", r"table1|transport_(target|trash)_bin_root|trash_main"),
            (r"gripper1_.*", r"table0|transport_start_bin(_lid)?_root"),
            (r"trash_main", r"table0|transport_start_bin(_lid)?_root"),
            (r"transport_start_bin_lid_root", r"table1|transport_(target|trash)_bin_root"),
            (r"transport_start_bin_root", r"table1"),
            (r"transport_(target|trash)_bin_root", r"table0"),
        ),
    ),
}

# MJX has no cylinder-box or cylinder-mesh collision: these become boxes of the same extent.
CYLINDERS_TO_BOXES: dict[str, list[str]] = {
    "lift": [],
    "can": [],
    "square": ["@peg2[0]"],  # the round peg (unnamed geom: "@" + its body)
    "transport": ["payload_neck", "payload_face"],
}


def check_task(task: str) -> None:
    task_spec(task)
    if task not in PORT_PATCHES:
        raise NotImplementedError(f"task {task!r} is not ported yet; ported: {tuple(PORT_PATCHES)}")


def controller_config() -> dict:
    """robosuite's default Panda composite controller: OSC_POSE arm + GRIP gripper."""
    from robosuite.controllers import load_composite_controller_config

    return load_composite_controller_config(controller="BASIC", robot="Panda")


def robosuite_env_kwargs(task: str, image_size: int = 84, controller_configs: dict | None = None) -> dict:
    """robomimic's env_kwargs for the task's image datasets (env_args JSON)."""
    check_task(task)
    spec = TASK_SPECS[task]
    return dict(
        robots=["Panda"] * spec.num_robots,
        controller_configs=controller_configs if controller_configs is not None else controller_config(),
        has_renderer=False,
        has_offscreen_renderer=True,
        ignore_done=True,
        use_object_obs=True,
        use_camera_obs=True,
        control_freq=20,
        camera_names=list(spec.camera_names),
        camera_heights=image_size,
        camera_widths=image_size,
        camera_depths=False,
        reward_shaping=False,
        **PORT_PATCHES[task].extra_kwargs,
    )


def make_robosuite_env(task: str, seed: int = 0, **overrides):
    """robosuite's own environment for `task` (the cross-check reference).

    hard_reset=False keeps the model robosuite sampled at construction (Lift's cube size is
    drawn when the model is built), so it stays the model the port was built from.
    """
    import robosuite

    kwargs = robosuite_env_kwargs(task)
    kwargs.update(has_offscreen_renderer=False, use_camera_obs=False, hard_reset=False)
    kwargs.update(overrides)
    np.random.seed(seed)  # robosuite draws model and placement randomness from np.random
    return robosuite.make(TASK_SPECS[task].env_name, **kwargs)


def versions() -> dict:
    return {
        "robosuite": _robosuite_version(),
        "mujoco": mujoco.__version__,
        "build": BUILD_VERSION,
    }


def _robosuite_version() -> str:
    try:
        return metadata.version("robosuite")
    except metadata.PackageNotFoundError:  # a machine that got its models by install_models
        return ROBOSUITE_VERSION


def friction_cone(name: str, what: str = "cone") -> int:
    """MuJoCo's mjtCone for "pyramidal" or "elliptic"; `what` names the setting in the error."""
    cones = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
    if name not in cones:
        raise ValueError(f"{what} must be one of {sorted(cones)}, got {name!r}")
    return int(cones[name])


def _cache_paths(task: str, robosuite_version: str | None = None, palm_hull_error: float | None = None,
                 object_hull_error: float | None = None) -> tuple[Path, Path, Path]:
    v = versions()
    key = f"{task}-rs{robosuite_version or v['robosuite']}-mj{v['mujoco']}-b{v['build']}"
    if palm_hull_error is not None:
        key += f"-palm{1e3 * palm_hull_error:g}mm"
    if object_hull_error is not None:
        key += f"-obj{1e3 * object_hull_error:g}mm"
    root = cache_dir("models")
    return root / f"{key}.mjb", root / f"{key}.robosuite.xml", root / f"{key}.json"


def _category(label: str, body_name: str, index: int, collision: dict[str, list[str]]) -> str | None:
    """A geom's category: patterns match its name, or "@body" / "@body[i]" (i-th colliding geom)."""
    for category, patterns in collision.items():
        for p in patterns:
            if p.startswith("@"):
                m = re.fullmatch(r"@(.+?)(?:\[(\d+)\])?", p)
                if re.fullmatch(m.group(1), body_name) and (m.group(2) is None or int(m.group(2)) == index):
                    return category
            elif re.fullmatch(p, label):
                return category
    return None


def patch_spec(spec: mujoco.MjSpec, task: str) -> dict:
    """Apply the MJX changes to robosuite's MjSpec in place; return a record of them."""
    patch = PORT_PATCHES[task]
    kept, removed, hulls, matched, gripper_bodies, palm_bodies = {}, [], {}, set(), set(), set()
    cyl_to_box = set(CYLINDERS_TO_BOXES.get(task, []))
    meshes = {mesh.name: mesh for mesh in spec.meshes}
    for body in spec.bodies:
        colliding = [g for g in body.geoms if g.contype != 0 or g.conaffinity != 0]  # others: visual
        for index, geom in enumerate(colliding):
            label = geom.name or f"@{body.name}[{index}]"
            category = _category(geom.name, body.name, index, patch.collision)
            if category is None:
                geom.contype, geom.conaffinity = 0, 0
                removed.append(label)
                continue
            geom.contype, geom.conaffinity = category_bits(category)
            kept[label] = category
            if category in HAND_CATEGORIES:
                gripper_bodies.add(body.name)
                if re.fullmatch(_PALM_GEOM, label):
                    palm_bodies.add(body.name)
            if label in cyl_to_box:
                if geom.type != mujoco.mjtGeom.mjGEOM_CYLINDER:
                    raise ValueError(f"{task}: geom {label!r} listed as cylinder but is {geom.type}")
                radius, half_height = geom.size[0], geom.size[1]
                geom.type = mujoco.mjtGeom.mjGEOM_BOX
                geom.size = [radius, radius, half_height]
                matched.add(label)
            if OBJECT_MAX_HULL_VERT is not None and category == "object" and geom.type == mujoco.mjtGeom.mjGEOM_MESH:
                mesh = meshes[geom.meshname]
                if mesh.maxhullvert < 0 or mesh.maxhullvert > OBJECT_MAX_HULL_VERT:
                    mesh.maxhullvert = OBJECT_MAX_HULL_VERT
                    hulls[geom.meshname] = OBJECT_MAX_HULL_VERT
    if cyl_to_box - matched:
        raise ValueError(f"{task}: cylinders to convert not found: {sorted(cyl_to_box - matched)}")
    excluded = []
    body_names = [b.name for b in spec.bodies]
    for pattern1, pattern2 in patch.unreachable:
        for b1 in body_names:
            for b2 in body_names:
                if re.fullmatch(pattern1, b1) and re.fullmatch(pattern2, b2):
                    spec.add_exclude(bodyname1=b1, bodyname2=b2)
                    excluded.append((b1, b2))
    if patch.unreachable and not excluded:
        raise ValueError(f"{task}: no bodies match the unreachable pairs")
    own_hand, palm_cross = hand_excludes(spec, gripper_bodies, palm_bodies)
    for name in patch.parked_bodies:
        body = spec.body(name)
        if body is None:
            raise ValueError(f"{task}: parked body {name!r} not in model")
        body.gravcomp = 1.0
    spec.option.iterations = SOLVER_ITERATIONS
    spec.option.ls_iterations = LS_ITERATIONS
    if patch.pyramidal_cone:
        spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    return {
        "kept": kept,
        "removed": removed,
        "cylinders_to_boxes": sorted(cyl_to_box),
        "max_hull_vert": hulls,
        "parked_gravcomp": list(patch.parked_bodies),
        "iterations": [SOLVER_ITERATIONS, LS_ITERATIONS],
        "cone": "pyramidal" if patch.pyramidal_cone else "elliptic",
        "excluded_body_pairs": excluded,
        "own_hand_body_pairs": own_hand,
        "palm_other_hand_body_pairs": palm_cross,
    }


def hand_excludes(spec: mujoco.MjSpec, gripper_bodies: set[str], palm_bodies: set[str]
                  ) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """<exclude> the body pairs of the hands that do not collide in the port; return
    (pairs within one hand, pairs of one hand's palm and another hand's bodies).

    Gripper geoms collide across hands, so Transport's fingers and pads cannot pass through the
    other hand's, but not:
    - within one hand: measured in MuJoCo C on the Lift model, at the finger joints' closed
      limits the finger meshes and pads overlap by 0.2-1.0 mm, so a hand closing on nothing
      would touch itself and stall sub-mm short of robosuite's gripper qpos;
    - a palm against the other hand (the cost noted at `_PALM_GEOM`).
    One-armed tasks lose every gripper x gripper pair this way, so their step costs nothing more.
    """
    hands: dict[str, set[str]] = {}
    for name in gripper_bodies:
        match = re.match(r"(gripper\d+)_", name)
        if match is None:
            raise ValueError(f"gripper geom on body {name!r}, which names no gripper")
        hands.setdefault(match.group(1), set()).add(name)
    own, across = [], []
    for hand, bodies in hands.items():
        ordered = sorted(bodies)
        own += [(b1, b2) for i, b1 in enumerate(ordered) for b2 in ordered[i + 1:]]
        others = sorted(b for other, members in hands.items() if other != hand for b in members)
        across += [(palm, b) for palm in sorted(bodies & palm_bodies) for b in others
                   if not (b in palm_bodies and b < palm)]  # palm x palm once
    for b1, b2 in own + across:
        spec.add_exclude(bodyname1=b1, bodyname2=b2)
    return own, across


def _robot_names(env, robot) -> dict:
    """MuJoCo names of one robot's joints, actuators and reference frames, as robosuite uses them."""
    m = env.sim.model
    arm = robot.part_controllers["right"]
    grip = robot.part_controllers["right_gripper"]
    return {
        "arm_joints": [m.joint_id2name(i) for i in arm.joint_index],
        "gripper_joints": list(grip.joint_index),
        "arm_actuators": [m.actuator_id2name(i) for i in robot._ref_actuators_indexes_dict["right"]],
        "gripper_actuators": [m.actuator_id2name(i) for i in robot._ref_actuators_indexes_dict["right_gripper"]],
        "grip_site": arm.ref_name,  # OSC reference and eef_pos
        "base_site": f"{arm.naming_prefix}{arm.part_name}_center",  # OSC origin frame
        "eef_body": robot.robot_model.eef_name["right"],  # eef_quat is this body's quaternion
        "prefix": robot.robot_model.naming_prefix,
    }


def _object_meta(obj) -> dict:
    return {
        "joint": obj.joints[0] if obj.joints else None,
        "root_body": obj.root_body,
        "bottom_offset": [float(x) for x in obj.bottom_offset],
        "top_offset": [float(x) for x in obj.top_offset],
        "horizontal_radius": float(obj.horizontal_radius),
        # only some objects define init_quat (the hammer); the sampler multiplies by it if present
        "init_quat": [float(x) for x in obj.init_quat] if hasattr(obj, "init_quat") else None,
    }


def _transport_meta(env) -> dict:
    """TwoArmTransport's placement constants and the geoms its success check looks at."""
    group = env.transport
    return {
        "objects": {key: _object_meta(obj) for key, obj in group.objects.items()},
        "table_offsets": [[float(x) for x in o] for o in env.table_offsets],
        "table_full_size": [float(x) for x in env.table_full_size],
        "bin_size": [float(x) for x in group.bin_size],
        "wall_thickness": {k: float(group.objects[k].wall_thickness) for k in ("start_bin", "target_bin")},
        "payload_geoms": list(group.payload.contact_geoms),
        "trash_geoms": list(group.trash.contact_geoms),
        "target_bin_base_geoms": list(group.target_bin.base_geoms),
        "trash_bin_base_geoms": list(group.trash_bin.base_geoms),
        "lid_handle_geoms": list(group.lid.handle_geoms),
    }


def read_mesh_vertices(path: str) -> np.ndarray:
    """(V, 3) float64 vertices of a mesh file in its own frame: MuJoCo's legacy binary .msh
    (int32 counts of vertices, normals, texture coordinates and faces, then float32 vertex
    triples), or any format trimesh reads (STL, OBJ)."""
    if path.lower().endswith(".msh"):
        raw = Path(path).read_bytes()
        if len(raw) < 16:
            raise ValueError(f"{path}: too short for a .msh header ({len(raw)} bytes)")
        nvert, nnormal, ntex, nface = (int(x) for x in np.frombuffer(raw[:16], np.int32))
        size = 16 + 4 * (3 * nvert + 3 * nnormal + 2 * ntex + 3 * nface)
        if min(nvert, nnormal, ntex, nface) < 0 or nvert == 0 or size != len(raw):
            raise ValueError(f"{path}: not a MuJoCo .msh file (header {nvert}, {nnormal}, {ntex}, {nface}; "
                             f"{len(raw)} bytes, expected {size})")
        return np.frombuffer(raw[16 : 16 + 12 * nvert], np.float32).reshape(-1, 3).astype(np.float64)
    import trimesh

    return np.asarray(trimesh.load(path, force="mesh").vertices, np.float64)


def reduce_mesh_hulls(spec: mujoco.MjSpec, geom_patterns, max_error: float, what: str = "mesh") -> dict:
    """Give the collision mesh of every mesh geom whose name fully matches one of
    `geom_patterns` the vertices of `hulls.reduced_hull` (within max_error metres inside its
    full hull), in place; return {mesh: [vertices before, after]}. `what` names the geoms in
    the error raised when none matches."""
    from gsrl_jax.sim.hulls import reduced_hull

    meshes = {mesh.name: mesh for mesh in spec.meshes}
    geoms = [g for body in spec.bodies for g in body.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]
    chosen = [g for g in geoms if g.name and any(re.fullmatch(p, g.name) for p in geom_patterns)]
    # A mesh a non-chosen geom also draws (robosuite's objects share one mesh between the
    # collision geom and the visual one) is copied, so that only the collision shape changes.
    shared = {g.meshname for g in geoms if g not in chosen}
    done, renamed = {}, {}
    for geom in chosen:
        if geom.meshname in renamed:
            geom.meshname = renamed[geom.meshname]
            continue
        if geom.meshname in done:
            continue
        mesh = meshes[geom.meshname]
        if not mesh.file:
            raise ValueError(f"{what} mesh {mesh.name!r} has no file to read its vertices from")
        verts = read_mesh_vertices(mesh.file) * np.asarray(mesh.scale, np.float64)
        keep = verts[reduced_hull(verts, max_error)]
        if mesh.name in shared:
            target = spec.add_mesh(name=f"{mesh.name}_reduced_hull")
            target.refpos, target.refquat = mesh.refpos, mesh.refquat
            target.inertia = mesh.inertia
            renamed[mesh.name] = target.name
            geom.meshname = target.name
        else:
            target = mesh
            target.file = ""
        target.scale = [1.0, 1.0, 1.0]
        target.uservert = keep.reshape(-1).tolist()
        done[mesh.name] = [int(len(verts)), int(len(keep))]
    if not done:
        raise ValueError(f"no {what} collision mesh found")
    return done


def reduce_palm_hulls(spec: mujoco.MjSpec, max_error: float) -> dict:
    """`reduce_mesh_hulls` for the palms' collision meshes."""
    return reduce_mesh_hulls(spec, [_PALM_GEOM], max_error, what="palm")


def _object_geom_patterns(task: str) -> list[str]:
    """The geom-name patterns of the task's colliding objects (PortPatch.collision["object"])."""
    return [p for p in PORT_PATCHES[task].collision.get("object", []) if not p.startswith("@")]


def reduce_object_hulls(spec: mujoco.MjSpec, task: str, max_error: float) -> dict:
    """`reduce_mesh_hulls` for the task's colliding object meshes. `_build` keeps the objects'
    masses and inertias as the full meshes give them (`_keep_inertia`), so that only their
    collision shapes change."""
    return reduce_mesh_hulls(spec, _object_geom_patterns(task), max_error, what=f"{task} object")


def _keep_inertia(model: mujoco.MjModel, reference: mujoco.MjModel, bodies) -> None:
    """Give `bodies` of `model` the mass, inertia and inertial frame they have in `reference`,
    and recompute the constants derived from them. Their geoms and sites then place themselves
    by their own pos / quat: the compiler marks a geom that sits at its body's inertial frame
    (geom_sameframe) and MuJoCo copies that frame to it, which would now be the reference's."""
    for b in bodies:
        model.body_mass[b] = reference.body_mass[b]
        model.body_inertia[b] = reference.body_inertia[b]
        model.body_ipos[b] = reference.body_ipos[b]
        model.body_iquat[b] = reference.body_iquat[b]
        model.geom_sameframe[model.geom_bodyid == b] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
        model.site_sameframe[model.site_bodyid == b] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
    mujoco.mj_setConst(model, mujoco.MjData(model))


def _build(task: str, palm_hull_error: float | None = None,
           object_hull_error: float | None = None) -> tuple[mujoco.MjModel, str, dict]:
    env = make_robosuite_env(task)
    xml = env.model.get_xml()
    meta = {
        "versions": versions(),
        "init_qpos": [list(map(float, r.init_qpos)) for r in env.robots],
        "init_noise": [float(r.initialization_noise["magnitude"]) for r in env.robots],
        "gripper_init_qpos": [list(map(float, r.gripper["right"].init_qpos)) for r in env.robots],
        "robots": [_robot_names(env, r) for r in env.robots],
        "controller_configs": controller_config(),  # for env_kwargs without robosuite
        "objects": {obj.name: _object_meta(obj) for obj in env.model.mujoco_objects},
        "table_offset": [float(x) for x in env.table_offset] if hasattr(env, "table_offset") else None,
    }
    if task == "transport":
        meta["transport"] = _transport_meta(env)
    live = env.sim.model._model
    spec = mujoco.MjSpec.from_string(xml)
    meta["patches"] = patch_spec(spec, task)
    if palm_hull_error is not None:
        meta["patches"]["palm_hull"] = {"max_error": palm_hull_error,
                                        "vertices": reduce_palm_hulls(spec, palm_hull_error)}
    reference = None
    if object_hull_error is not None:
        reference = spec.copy().compile()
        meta["patches"]["object_hull"] = {"max_error": object_hull_error,
                                          "vertices": reduce_object_hulls(spec, task, object_hull_error)}
    model = spec.compile()
    if reference is not None:
        patterns = _object_geom_patterns(task)
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
        bodies = sorted({int(model.geom_bodyid[g]) for g, name in enumerate(names)
                         if int(model.geom_type[g]) == mujoco.mjtGeom.mjGEOM_MESH
                         and any(re.fullmatch(p, name) for p in patterns)})
        _keep_inertia(model, reference, bodies)
    # robosuite's reset moves some bodies in the compiled model (PickPlace's bins and visual
    # target objects); take those poses from its live model.
    names = lambda mm: [mujoco.mj_id2name(mm, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(mm.nbody)]
    if names(model) != names(live):
        raise RuntimeError(f"{task}: patched model's bodies differ from robosuite's")
    model.body_pos[:] = live.body_pos
    model.body_quat[:] = live.body_quat
    env.close()
    return model, xml, meta


def load_model(task: str, rebuild: bool = False, palm_hull_error: float | None = None,
               object_hull_error: float | None = None) -> tuple[mujoco.MjModel, dict]:
    """The MJX-ready MjModel for `task` and its build record, from the cache or robosuite.
    palm_hull_error (metres): the palms collide as hulls of fewer vertices, within that distance
    inside their full hulls (`reduce_palm_hulls`); object_hull_error: the same for the task's
    object meshes (`reduce_object_hulls`; their masses and inertias kept); None keeps
    robosuite's full hulls."""
    check_task(task)
    for name, value in (("palm_hull_error", palm_hull_error), ("object_hull_error", object_hull_error)):
        if value is not None and not value >= 0:
            raise ValueError(f"{name} must be None or >= 0 metres, got {value}")
    mjb, xml_path, meta_path = _cache_paths(task, palm_hull_error=palm_hull_error,
                                            object_hull_error=object_hull_error)
    if rebuild or not (mjb.exists() and meta_path.exists()):
        model, xml, meta = _build(task, palm_hull_error, object_hull_error)
        atomic_write_text(xml_path, xml)
        atomic_write_text(meta_path, json.dumps(meta, indent=1))
        with atomic_path(mjb) as tmp:
            mujoco.mj_saveModel(model, str(tmp), None)
    return mujoco.MjModel.from_binary_path(str(mjb)), json.loads(meta_path.read_text())


def robosuite_xml(task: str) -> str:
    """robosuite's unpatched MJCF the cached model was built from, its asset files named
    inside this machine's robosuite (`relocate_robosuite_assets`)."""
    load_model(task)
    return relocate_robosuite_assets(_cache_paths(task)[1].read_text())


def relocate_robosuite_assets(xml: str, robosuite_dir: str | None = None) -> str:
    """`xml` with every absolute asset path under another install's robosuite package that
    does not exist here pointed into `robosuite_dir` (default: this machine's robosuite
    package, found without importing it). robosuite's MJCF names its meshes and textures by
    the absolute paths of the install that wrote it, so a model cache built elsewhere (another
    checkout, a CI runner) names files that are not here. Paths that exist are kept, and
    without a robosuite here the XML is returned as it is."""
    if robosuite_dir is None:
        import importlib.util

        found = importlib.util.find_spec("robosuite")
        if found is None or not found.submodule_search_locations:
            return xml
        robosuite_dir = list(found.submodule_search_locations)[0]
    root = Path(robosuite_dir)

    def move(match: re.Match) -> str:
        path = match.group(2)
        if not path.startswith("/") or Path(path).exists() or "/robosuite/" not in path:
            return match.group(0)
        inside = path.rsplit("/robosuite/", 1)[1]
        return f'{match.group(1)}"{root / inside}"'

    return re.sub(r'(\bfile=)"([^"]+)"', move, xml)


# ----------------------------------------------------------------------------- shipping
# A compiled model is 45-115 MB (robosuite's visual meshes and decoded textures). To run on a
# machine without robosuite (the GPU box), ship the cached binary model, gzip-compressed
# (lift ~24 MB), and install it into that machine's cache: the identical model, no rebuild.


def export_models(out_dir: str | Path, tasks=TASKS) -> list[Path]:
    import gzip

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for task in tasks:
        load_model(task)
        mjb, _, meta_path = _cache_paths(task)
        with atomic_path(out / f"{mjb.name}.gz") as tmp:
            with gzip.open(tmp, "wb", compresslevel=6) as f:
                f.write(mjb.read_bytes())
        atomic_write_text(out / meta_path.name, meta_path.read_text())
        written.append(out / f"{mjb.name}.gz")
    return written


def install_models(in_dir: str | Path) -> list[str]:
    """Copy exported models (*.mjb.gz + *.json) into this machine's model cache."""
    import gzip

    installed = []
    for gz in sorted(Path(in_dir).glob("*.mjb.gz")):
        meta_src = gz.with_name(gz.name[: -len(".mjb.gz")] + ".json")
        root = cache_dir("models")
        with atomic_path(root / gz.name[: -len(".gz")]) as tmp:
            with gzip.open(gz, "rb") as f:
                tmp.write_bytes(f.read())
        atomic_write_text(root / meta_src.name, meta_src.read_text())
        installed.append(gz.name)
    return installed


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Build, export or install the MJX task models.")
    parser.add_argument("--export", metavar="DIR", help="write compressed cached models here")
    parser.add_argument("--install", metavar="DIR", help="install exported models into the cache")
    parser.add_argument("--tasks", default=",".join(TASKS))
    args = parser.parse_args()
    chosen = args.tasks.split(",")
    if args.install:
        print(install_models(args.install))
    elif args.export:
        print(export_models(args.export, chosen))
    else:
        for t in chosen:
            load_model(t, rebuild=True)
