"""The WidowX Bridge suite of SimplerEnv, rebuilt from primitives: four pick-and-place tasks, 24 trials each.

One scene holds every task's objects, so one compiled program serves all 96 trials: a trial's task
decides which source object and which target are placed on the table; the others rest out of sight
(sources on the table plane far behind the camera, targets parked likewise).

Objects (dynamic, free joints): spoon (a capsule handle with a box bowl), carrot (a capsule), green block
(a 3 cm cube), eggplant (a fat capsule). Targets (mocap bodies: fixed in a trial, placed per trial):
towel (a thin box), plate (a thin box collider under a visual disc), yellow block (a 3 cm cube), yellow
basket (a floor and four walls). Trials, as in SimplerEnv: the source and the target take two different
corners of a square of half edge 7.5 cm around (0.30, 0.0) (12 ordered pairs) times two source
orientations (yaw 0 and 90 deg) = 24 per task. Episodes last 60 control steps (eggplant: 120) at 5 Hz.

Demonstration trials (``demonstration_trials``) are drawn elsewhere: anywhere in that square plus a margin, any
source yaw, never an evaluation trial, so what is learnt from them can be measured on the 96 above.

Success (SimplerEnv's Bridge tasks, https://github.com/simpler-env/SimplerEnv): the source rests on (in) the target: its centre lies within the target's
half extent + 3 mm in the target's frame; its bottom is 0..2 cm above the target's top (basket: 0..6 cm
above its floor); it touches the target; and the carrot and the block touch nothing else but the target or
the robot (not the table). An episode succeeds when this held at any step (SimplerEnv ends the episode
there). A grasp is both finger pads touching the source; the episode's grasp flag is "ever grasped".
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cronus_jax.sim import robots

TASKS = ("spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket")
INSTRUCTIONS = ("put the spoon on the towel", "put carrot on plate",
                "stack the green block on the yellow block", "put eggplant into yellow basket")
EPISODE_STEPS = (60, 60, 60, 120)
CENTER = (0.30, 0.0)
HALF_EDGE = 0.075
SOURCE_YAWS = (0.0, math.pi / 2)
XY_MARGIN, Z_GAP, BASKET_Z_GAP = 0.003, 0.02, 0.06
CAMERA = "3rd_view"
# 0.36 m up and 0.16 m from the base, behind it and to its right, so the upper arm does not hide the workspace.
CAMERA_POS, CAMERA_LOOKAT, CAMERA_FOVY = (-0.05, -0.15, 0.36), (0.32, 0.0, 0.0), 42.0
CONTACT_DIST = 1e-3  # a contact counts as touching within 1 mm
MAX_GEOM_PAIRS = 6


@dataclasses.dataclass(frozen=True)
class Part:
    """One object of the suite: its geoms (name, type, size, pos, rgba, rendered collider?)."""

    name: str
    geoms: tuple
    rest_height: float  # centre height above what it rests on (sources), or top height (targets)
    half_extent: tuple[float, float] = (0.0, 0.0)  # targets: the xy half extent success is measured in
    mass: float = 0.03


_B, _C, _S = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER
# (name, type, size, pos, rgba, collides)
SOURCES = (
    Part("spoon", (("spoon_handle", _C, (0.007, 0.045, 0), (-0.015, 0, 0), (0.75, 0.75, 0.8, 1), True),
                   ("spoon_bowl", _B, (0.02, 0.014, 0.006), (0.045, 0, -0.001), (0.75, 0.75, 0.8, 1), True)),
         rest_height=0.007, mass=0.03),
    Part("carrot", (("carrot", _C, (0.012, 0.038, 0), (0, 0, 0), (0.95, 0.45, 0.1, 1), True),), rest_height=0.012),
    Part("green_block", (("green_block", _B, (0.015, 0.015, 0.015), (0, 0, 0), (0.1, 0.7, 0.2, 1), True),),
         rest_height=0.015, mass=0.02),
    Part("eggplant", (("eggplant", _C, (0.019, 0.035, 0), (0, 0, 0), (0.35, 0.1, 0.45, 1), True),),
         rest_height=0.019, mass=0.05),
)
_YELLOW = (0.95, 0.8, 0.1, 1)
TARGETS = (
    Part("towel", (("towel", _B, (0.065, 0.065, 0.002), (0, 0, 0.002), (0.3, 0.45, 0.85, 1), True),),
         rest_height=0.004, half_extent=(0.065, 0.065)),
    Part("plate", (("plate", _B, (0.06, 0.06, 0.005), (0, 0, 0.005), (1, 1, 1, 0), True),
                   ("plate_rim", _S, (0.075, 0.005, 0), (0, 0, 0.005), (0.92, 0.92, 0.95, 1), False)),
         rest_height=0.01, half_extent=(0.06, 0.06)),
    Part("yellow_block", (("yellow_block", _B, (0.015, 0.015, 0.015), (0, 0, 0.015), _YELLOW, True),),
         rest_height=0.03, half_extent=(0.015, 0.015)),
    Part("basket", (("basket_floor", _B, (0.065, 0.075, 0.003), (0, 0, 0.003), _YELLOW, True),
                    ("basket_wall_x0", _B, (0.004, 0.075, 0.025), (-0.065, 0, 0.025), _YELLOW, True),
                    ("basket_wall_x1", _B, (0.004, 0.075, 0.025), (0.065, 0, 0.025), _YELLOW, True),
                    ("basket_wall_y0", _B, (0.065, 0.004, 0.025), (0, -0.075, 0.025), _YELLOW, True),
                    ("basket_wall_y1", _B, (0.065, 0.004, 0.025), (0, 0.075, 0.025), _YELLOW, True)),
         rest_height=0.006, half_extent=(0.061, 0.071)),
)
# Which sources must touch nothing but the target (or the robot) to count as placed.
EXCLUSIVE_CONTACT = (False, True, True, False)


def _parked_source(i: int) -> tuple[float, float, float]:
    return (-2.0 - 0.4 * i, 2.0, SOURCES[i].rest_height)


def _parked_target(i: int) -> tuple[float, float, float]:
    return (-2.0 - 0.4 * i, -2.0, 0.0)


def build_model() -> mujoco.MjModel:
    robot = robots.get_robot("widowx")
    spec = robots.robot_spec(robot)
    table = robots.add_table(spec)
    spec.worldbody.add_camera(name=CAMERA, pos=list(CAMERA_POS), fovy=CAMERA_FOVY,
                              xyaxes=robots.lookat_xyaxes(CAMERA_POS, CAMERA_LOOKAT))
    pairs = []
    for i, part in enumerate(SOURCES):
        body = spec.worldbody.add_body(name=part.name, pos=list(_parked_source(i)))
        body.add_freejoint(name=part.name)
        for gname, gtype, size, pos, rgba, _ in part.geoms:
            body.add_geom(name=gname, type=gtype, size=list(size), pos=list(pos), rgba=list(rgba),
                          contype=0, conaffinity=0, mass=part.mass / len(part.geoms),
                          **({"quat": [0.7071068, 0, 0.7071068, 0]} if gtype == _C else {}))  # capsules along x
            pairs += [(gname, table)] + [(g, gname) for g in robot.contact_geoms]
    for i, part in enumerate(TARGETS):
        body = spec.worldbody.add_body(name=part.name, pos=list(_parked_target(i)), mocap=True)
        for gname, gtype, size, pos, rgba, collides in part.geoms:
            body.add_geom(name=gname, type=gtype, size=list(size), pos=list(pos), rgba=list(rgba),
                          contype=0, conaffinity=0, group=0 if rgba[3] > 0 else 3)
            if collides:
                pairs += [(src_geom[0], gname) for src_geom in SOURCES[i].geoms]
    robots.add_pairs(spec, pairs)
    # MJX runs every listed pair's collision function each step; only the nearest few per geom-type group
    # (by bounding spheres) can touch here, so let its broad phase keep those and skip the parked objects.
    spec.add_numeric(name="max_geom_pairs", data=[MAX_GEOM_PAIRS])
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static ids the suite's jitted functions index with (read from the compiled model once)."""

    source_qpos: tuple[int, ...]  # qpos address of each source's free joint
    source_body: tuple[int, ...]
    target_mocap: tuple[int, ...]
    target_body: tuple[int, ...]
    source_geoms: np.ndarray  # (n_tasks, ngeom) bool
    target_geoms: np.ndarray  # (n_tasks, ngeom) bool
    table_geom: int
    pad_geoms: tuple[int, int]

    @classmethod
    def of(cls, m: mujoco.MjModel) -> "Layout":
        name2id = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        body = lambda n: name2id(mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        geom = lambda n: name2id(mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        src_geoms = np.zeros((len(TASKS), m.ngeom), bool)
        tgt_geoms = np.zeros((len(TASKS), m.ngeom), bool)
        for t in range(len(TASKS)):
            src_geoms[t, [geom(g[0]) for g in SOURCES[t].geoms]] = True
            tgt_geoms[t, [geom(g[0]) for g in TARGETS[t].geoms if g[5]]] = True
        pads = robots.get_robot("widowx").pads
        return cls(
            source_qpos=tuple(int(m.jnt_qposadr[m.body_jntadr[body(p.name)]]) for p in SOURCES),
            source_body=tuple(body(p.name) for p in SOURCES),
            target_mocap=tuple(int(m.body_mocapid[body(p.name)]) for p in TARGETS),
            target_body=tuple(body(p.name) for p in TARGETS),
            source_geoms=src_geoms, target_geoms=tgt_geoms, table_geom=geom("table"),
            pad_geoms=(geom(pads[0]), geom(pads[1])))


def trials() -> dict[str, np.ndarray]:
    """All 96 trials as arrays (the trial pytree is data: one program serves them all)."""
    corners = [(CENTER[0] + sx * HALF_EDGE, CENTER[1] + sy * HALF_EDGE) for sx in (-1, 1) for sy in (-1, 1)]
    rows = []
    for task in range(len(TASKS)):
        for s, src in enumerate(corners):
            for t, tgt in enumerate(corners):
                if s == t:
                    continue
                for yaw in SOURCE_YAWS:
                    rows.append((task, *src, yaw, *tgt, EPISODE_STEPS[task]))
    rows = np.asarray(rows, np.float64)
    return {"trial_id": np.arange(len(rows), dtype=np.int32), "task": rows[:, 0].astype(np.int32),
            "source_xy": rows[:, 1:3].astype(np.float32), "source_yaw": rows[:, 3].astype(np.float32),
            "target_xy": rows[:, 4:6].astype(np.float32), "target_yaw": np.zeros(len(rows), np.float32),
            "episode_steps": rows[:, 6].astype(np.int32)}


# Demonstration trials (``demonstration_trials``): drawn anywhere in the square the evaluation grid spans plus a
# margin, never one of the evaluation trials, with ids from DEMONSTRATION_ID_OFFSET on (the evaluation's are
# 0..95), so the per-trial keys, folded from the trial id, never repeat an evaluation trial's.
DEMONSTRATION_ID_OFFSET = 1_000_000
# xy half extents (m) of what must not overlap, in the object's own frame (x: a source's long axis). A source's
# short side is widened to FINGER_REACH, the open WidowX fingers' half span (3.7 cm) plus a pad: the expert
# closes them across the long axis, so they straddle that side on the way down and must miss the target too
# (the basket's walls and the yellow block stand 3-5 cm tall). Targets: the plate's rim disc, the basket's walls.
FINGER_REACH = 0.045
SOURCE_FOOTPRINT = ((0.067, FINGER_REACH), (0.05, FINGER_REACH), (0.015, FINGER_REACH), (0.054, FINGER_REACH))
TARGET_FOOTPRINT = ((0.065, 0.065), (0.075, 0.075), (0.015, 0.015), (0.069, 0.079))
# Minimum gap (m) between a source's and its target's footprints: with the footprints above, source and target
# centres end up at least about 4 cm (the blocks) or 13 cm (the other tasks) apart; the evaluation's are 15 cm.
MIN_CLEARANCE = 0.01
# A draw within this of an evaluation trial (xy in m, yaw in rad) counts as that trial and is drawn again.
SAME_TRIAL_XY, SAME_TRIAL_YAW = 1e-3, 1e-2


def footprint_gap(source_xy, source_yaw, source_half, target_xy, target_yaw, target_half) -> float:
    """A lower bound on the xy distance between two rectangles (centre, yaw, half extents): the largest gap
    between their projections on the four edge normals (separating axis test; negative when they overlap)."""
    def axes(yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        return np.asarray([[c, s], [-s, c]])

    a, b = axes(source_yaw), axes(target_yaw)
    between = np.asarray(target_xy, np.float64) - np.asarray(source_xy, np.float64)
    gaps = [abs(n @ between) - np.abs(a @ n) @ np.asarray(source_half) - np.abs(b @ n) @ np.asarray(target_half)
            for n in (*a, *b)]
    return float(max(gaps))


def is_evaluation_trial(task, source_xy, source_yaw, target_xy, evaluation: dict) -> bool:
    """Whether this layout is one of `evaluation`'s trials (within SAME_TRIAL_XY and SAME_TRIAL_YAW)."""
    same = ((evaluation["task"] == task)
            & np.all(np.abs(evaluation["source_xy"] - source_xy) <= SAME_TRIAL_XY, axis=-1)
            & (np.abs(evaluation["source_yaw"] - source_yaw) <= SAME_TRIAL_YAW)
            & np.all(np.abs(evaluation["target_xy"] - target_xy) <= SAME_TRIAL_XY, axis=-1))
    return bool(same.any())


def demonstration_trials(count: int, seed: int, margin: float = 0.03, tasks: tuple[int, ...] | None = None,
                         start: int = 0) -> dict[str, np.ndarray]:
    """`count` trials for demonstrations, in ``trials()``'s keys and dtypes, none of them an evaluation trial.

    Trial ``start + i`` has task ``tasks[(start + i) % len(tasks)]`` (default: all the suite's tasks, in
    order), source and target xy uniform in the square the evaluation corners span grown by `margin` (m) on
    every side, the source's yaw uniform in [0, pi) (the target's stays 0, as in the evaluation), and its
    suite's episode length. A draw whose footprints (``SOURCE_FOOTPRINT``, ``TARGET_FOOTPRINT``) come within
    ``MIN_CLEARANCE`` of each other, or that equals an evaluation trial, is drawn again. Each trial comes from
    its own generator seeded by (seed, index), so trial i is the same whatever `count` and `start` a call asks
    for: consecutive calls extend one stream. Ids are ``DEMONSTRATION_ID_OFFSET + index``.
    """
    if count < 0 or start < 0:
        raise ValueError(f"count={count} and start={start} must be >= 0.")
    if margin < 0:
        raise ValueError(f"margin={margin} must be >= 0.")
    tasks = tuple(range(len(TASKS))) if tasks is None else tuple(int(t) for t in tasks)
    if not tasks or any(not 0 <= t < len(TASKS) for t in tasks):
        raise ValueError(f"tasks={tasks}; expected task ids in [0, {len(TASKS)}).")
    evaluation = trials()
    low = np.asarray(CENTER) - HALF_EDGE - margin
    high = np.asarray(CENTER) + HALF_EDGE + margin
    rows = []
    for index in range(start, start + count):
        rng = np.random.default_rng([seed, index])
        task = tasks[index % len(tasks)]
        while True:
            source, target = rng.uniform(low, high), rng.uniform(low, high)
            yaw = rng.uniform(0.0, math.pi)
            source, target, yaw = source.astype(np.float32), target.astype(np.float32), np.float32(yaw)
            if (footprint_gap(source, yaw, SOURCE_FOOTPRINT[task], target, 0.0, TARGET_FOOTPRINT[task])
                    >= MIN_CLEARANCE and not is_evaluation_trial(task, source, yaw, target, evaluation)):
                break
        rows.append((index, task, source, yaw, target))
    n = len(rows)
    task = np.asarray([r[1] for r in rows], np.int32)
    return {"trial_id": np.asarray([DEMONSTRATION_ID_OFFSET + r[0] for r in rows], np.int32), "task": task,
            "source_xy": np.asarray([r[2] for r in rows], np.float32).reshape(n, 2),
            "source_yaw": np.asarray([r[3] for r in rows], np.float32),
            "target_xy": np.asarray([r[4] for r in rows], np.float32).reshape(n, 2),
            "target_yaw": np.zeros(n, np.float32), "episode_steps": np.asarray(EPISODE_STEPS, np.int32)[task]}


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def place(layout: Layout, qpos0: jax.Array, mocap_pos0: jax.Array, mocap_quat0: jax.Array, trial: dict
          ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """qpos and mocap poses with the trial's source and target on the table (others stay parked)."""
    task = trial["task"]
    src_adr = jnp.asarray(layout.source_qpos)[task]
    z = jnp.asarray([p.rest_height for p in SOURCES])[task] + 0.002  # dropped from 2 mm
    pose = jnp.concatenate([trial["source_xy"], z[None], _yaw_quat(trial["source_yaw"])]).astype(qpos0.dtype)
    qpos = jax.lax.dynamic_update_slice(qpos0, pose, (src_adr,))
    mid = jnp.asarray(layout.target_mocap)[task]
    mocap_pos = mocap_pos0.at[mid].set(jnp.concatenate([trial["target_xy"], jnp.zeros(1)]).astype(mocap_pos0.dtype))
    mocap_quat = mocap_quat0.at[mid].set(_yaw_quat(trial["target_yaw"]).astype(mocap_quat0.dtype))
    return qpos, mocap_pos, mocap_quat


def parked_qpos(m: mujoco.MjModel, layout: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    qpos = m.qpos0.copy()
    for i, adr in enumerate(layout.source_qpos):
        qpos[adr:adr + 7] = [*_parked_source(i), 1, 0, 0, 0]
    mocap_pos = np.zeros((m.nmocap, 3))
    mocap_pos[list(layout.target_mocap)] = [_parked_target(i) for i in range(len(TARGETS))]
    mocap_quat = np.tile([1.0, 0, 0, 0], (m.nmocap, 1))
    return qpos, mocap_pos, mocap_quat


def _touching(contact_geom: jax.Array, active: jax.Array, mask_a: jax.Array, mask_b: jax.Array) -> jax.Array:
    g1, g2 = contact_geom[:, 0], contact_geom[:, 1]
    hit = (mask_a[g1] & mask_b[g2]) | (mask_a[g2] & mask_b[g1])
    return jnp.any(hit & active)


def privileged(layout: Layout, d, trial: dict) -> dict[str, jax.Array]:
    """What a scripted expert may see: source and target poses and sizes."""
    task = trial["task"]
    src_body = jnp.asarray(layout.source_body)[task]
    tgt_body = jnp.asarray(layout.target_body)[task]
    return {"source_pos": d.xpos[src_body], "source_rot": d.xmat[src_body].reshape(3, 3),
            "target_pos": d.xpos[tgt_body], "target_yaw": trial["target_yaw"],
            "source_rest": jnp.asarray([p.rest_height for p in SOURCES])[task],
            "target_top": jnp.asarray([p.rest_height for p in TARGETS])[task],
            "drop_height": jnp.asarray([0.012, 0.015, 0.012, 0.04])[task]}


def evaluate(layout: Layout, d, trial: dict) -> dict[str, jax.Array]:
    """Per-step flags: grasped (both pads touch the source) and placed (the success geometry + contacts)."""
    task = trial["task"]
    contact = d._impl.contact
    active = contact.dist < CONTACT_DIST
    src = jnp.asarray(layout.source_geoms)[task]
    tgt = jnp.asarray(layout.target_geoms)[task]
    one = lambda gid: jnp.zeros(src.shape, bool).at[gid].set(True)  # noqa: E731
    grasped = (_touching(contact.geom, active, src, one(layout.pad_geoms[0]))
               & _touching(contact.geom, active, src, one(layout.pad_geoms[1])))
    touches_target = _touching(contact.geom, active, src, tgt)
    touches_table = _touching(contact.geom, active, src, one(layout.table_geom))
    info = privileged(layout, d, trial)
    c, s = jnp.cos(trial["target_yaw"]), jnp.sin(trial["target_yaw"])
    rel = info["source_pos"] - info["target_pos"]
    local = jnp.stack([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
    half = jnp.asarray([p.half_extent for p in TARGETS])[task] + XY_MARGIN
    xy_ok = jnp.all(jnp.abs(local) <= half)
    gap = rel[2] - info["source_rest"] - info["target_top"]
    z_ok = (gap >= -0.005) & (gap <= jnp.where(task == 3, BASKET_Z_GAP, Z_GAP))
    exclusive = jnp.asarray(EXCLUSIVE_CONTACT)[task]
    placed = xy_ok & z_ok & touches_target & ~(exclusive & touches_table)
    return {"grasped": grasped, "placed": placed}


def make_task():
    from cronus_jax.sim.env import Task

    m = build_model()
    layout = Layout.of(m)
    qpos, mocap_pos, mocap_quat = parked_qpos(m, layout)
    return Task(name="widowx_bridge", robot=robots.get_robot("widowx"), model=m, trials=trials(),
                instructions=INSTRUCTIONS, task_names=TASKS, cameras=(CAMERA,),
                place=lambda q, mp, mq, trial: place(layout, q, mp, mq, trial),
                evaluate=lambda d, trial: evaluate(layout, d, trial),
                privileged=lambda d, trial: privileged(layout, d, trial),
                workspace=((0.1, -0.3, 0.0), (0.5, 0.3, 0.3)), base_qpos=qpos, base_mocap=(mocap_pos, mocap_quat),
                demonstration_trials=demonstration_trials)
