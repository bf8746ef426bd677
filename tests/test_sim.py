"""The simulator layer: the three arms' IK tracking and grasp-and-lift under contact physics, the Bridge
suite's env API (brax wrappers, determinism, trials as data, camera), and the scripted experts.

Each arm compiles one program (a lax.scan of control steps); the Bridge tests share a handful.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: MuJoCo's renderer is a reference here

import functools  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from mujoco import mjx  # noqa: E402

from cronus_jax.sim import control, robots, rollout  # noqa: E402
from cronus_jax.sim.env import ManipulationEnv  # noqa: E402
from cronus_jax.sim.tasks import bridge, make_task  # noqa: E402

GRIP = {"open_positive": (1.0, -1.0), "close_positive": (-1.0, 1.0), "relative": (-1.0, 1.0)}


def _moves(start, goal, step=0.02):
    """Delta actions from `start` to `goal` in at most `step` metres each."""
    out, pos = [], np.asarray(start, float)
    while np.linalg.norm(goal - pos) > 1e-9:
        delta = np.clip(goal - pos, -step, step)
        out.append(delta)
        pos = pos + delta
    return out


def lift_script(robot, tool_start):
    """Open-loop actions: above the box, down, close, lift 10 cm, with three hold steps after each waypoint.

    Returns (actions (T, 7), settled (T,) bool: the last hold step of each waypoint, last waypoint)."""
    centre, _, _ = robots.LIFT_BOXES[robot.name]
    grasp = np.asarray(centre) + [0, 0, robot.grasp_offset]
    waypoints = [grasp + [0, 0, 0.08], grasp, grasp, grasp + [0, 0, 0.10]]
    mode = control.Controller.build(lift_model(robot.name), robot).gripper_mode
    grip_open, grip_close = GRIP[mode]
    if mode == "relative":
        grip_open = 0.0  # "no change": the gripper starts open
    actions, settled, pos = [], [], np.asarray(tool_start, float)
    for goal, close in zip(waypoints, [False, False, True, True]):
        g = grip_close if close else grip_open
        moves = _moves(pos, goal) + [np.zeros(3)] * 3
        actions += [[*delta, 0, 0, 0, g] for delta in moves]
        settled += [False] * (len(moves) - 1) + [True]
        pos = goal
    return np.asarray(actions, np.float32), np.asarray(settled), waypoints[-1]


@functools.lru_cache(maxsize=None)
def lift_model(name):
    return robots.lift_scene(robots.get_robot(name))


@pytest.mark.parametrize("name", ["widowx", "franka", "google_robot"])
def test_arm_tracks_ik_targets_and_lifts_a_box_under_contact(name):
    robot = robots.get_robot(name)
    m = lift_model(name)
    c = control.Controller.build(m, robot)
    d = mujoco.MjData(m)
    d.qpos[list(c.arm_qpos)] = robot.home
    d.qpos[list(c.finger_qpos)] = robot.finger_open
    mujoco.mj_forward(m, d)
    box_qpos = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "box")]
    box_z0 = d.qpos[box_qpos + 2]
    mx, dx = jax.device_put(mjx.put_model(m)), jax.device_put(mjx.put_data(m, d))
    cs = control.init_control(c, dx)
    actions, settled, last = lift_script(robot, np.asarray(cs.target_pos))

    @jax.jit
    def run(dx, cs, actions):
        def body(carry, a):
            d, cs = control.control_step(c, mx, *carry, a)
            return (d, cs), (control.tool_pose(c, d)[0], cs.target_pos, d.qpos[box_qpos + 2])
        return jax.lax.scan(body, (dx, cs), actions)

    _, (tool, target, box_z) = run(dx, cs, jnp.asarray(actions))
    tool, target, box_z = map(np.asarray, (tool, target, box_z))
    err = np.linalg.norm(tool - target, axis=-1)
    # While the gripper is empty (the first two waypoints), the arm reaches its IK targets within 5 mm.
    free = settled & (np.cumsum(settled) <= 2)
    assert free.sum() == 2
    assert err[free].max() < 0.005, err[free]
    np.testing.assert_allclose(target[-1], last, atol=1e-5)  # the script's last waypoint was commanded
    # Held by contact and friction alone: the box rose with the hand (at least 8 of the 10 cm).
    assert box_z[-1] - box_z0 > 0.08, (box_z0, box_z[-1])


@pytest.mark.parametrize("name", ["widowx", "franka", "google_robot"])
def test_ik_solution_reaches_random_reachable_poses(name):
    """Targets are forward kinematics of random joint angles near home, so they are reachable."""
    robot = robots.get_robot(name)
    m = lift_model(name)
    c = control.Controller.build(m, robot)
    mx = jax.device_put(mjx.put_model(m))
    dx = jax.device_put(mjx.make_data(mx))
    rng = np.random.default_rng(0)
    home = np.asarray(robot.home)
    goals = home + rng.uniform(-0.15, 0.15, (8, len(home)))

    # One compiled kinematics program for the goals and the solutions, one for the solver.
    pose = jax.jit(jax.vmap(lambda q: control.arm_kinematics(c, mx, dx, q)[:2]))

    @jax.jit
    @jax.vmap
    def solve(pos, rot):
        """A few control periods of warm-started iterations from home, as in a rollout."""
        ik = lambda _, q: control.solve_ik(c, mx, dx, q, pos, rot)  # noqa: E731
        return jax.lax.fori_loop(0, 3, ik, jnp.asarray(home, jnp.float32))

    pos, rot = pose(jnp.asarray(goals, jnp.float32))
    reached_pos, reached_rot = pose(solve(pos, rot))
    pos_err = jnp.linalg.norm(reached_pos - pos, axis=-1)
    rot_err = jnp.linalg.norm(jax.vmap(control.rotation_error)(reached_rot, rot), axis=-1)
    assert float(pos_err.max()) < 0.005 and float(rot_err.max()) < 0.02, (pos_err, rot_err)


def test_rpy_round_trip_and_convention():
    rpy = jnp.asarray([[0.3, -0.4, 1.2], [-1.0, 0.2, -2.5]])
    r = control.rpy_to_matrix(rpy)
    np.testing.assert_allclose(control.matrix_to_rpy(r), rpy, atol=1e-6)
    # Extrinsic x-y-z: Rz(yaw) @ Ry(pitch) @ Rx(roll), as in scipy's Rotation.from_euler("xyz").
    def axis(k, a):
        e = np.zeros(3)
        e[k] = 1
        kx = np.cross(np.eye(3), e)
        return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx
    want = axis(2, 1.2) @ axis(1, -0.4) @ axis(0, 0.3)
    np.testing.assert_allclose(r[0], want, atol=1e-6)


# --- the Bridge suite -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bridge_env():
    return ManipulationEnv(make_task("widowx_bridge"), render_images=False)


def test_bridge_trials_are_the_papers_layout(bridge_env):
    trials = bridge_env.task.trials
    assert bridge_env.num_trials == 96
    for t, steps in enumerate(bridge.EPISODE_STEPS):
        sel = trials["task"] == t
        assert sel.sum() == 24 and set(trials["episode_steps"][sel]) == {steps}
        pairs = {(tuple(s), tuple(g), y) for s, g, y in zip(trials["source_xy"][sel].round(4),
                                                            trials["target_xy"][sel].round(4), trials["source_yaw"][sel])}
        assert len(pairs) == 24  # 12 ordered corner pairs x 2 orientations, all distinct
        assert np.all(np.linalg.norm(trials["source_xy"][sel] - trials["target_xy"][sel], axis=-1) > 0.1)
    assert bridge.INSTRUCTIONS[2] == "stack the green block on the yellow block"


@pytest.mark.slow
def test_bridge_same_key_gives_bit_identical_states_and_brax_wrappers_work(bridge_env):
    from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper

    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(bridge_env, episode_length=3, action_repeat=1)))
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    action = jnp.tile(jnp.asarray([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 1.0]), (2, 1))

    def run():
        s = reset(keys)
        states = [s]
        for _ in range(4):
            s = step(s, action)
            states.append(s)
        return states

    a, b = run(), run()
    for sa, sb in zip(a, b):
        for x, y in zip(jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The episode wrapper ends episodes after 3 steps; the auto-reset restores the first state.
    assert np.all(np.asarray(a[3].done) == 1)
    first = np.asarray(a[0].pipeline_state.data.qpos)
    np.testing.assert_array_equal(np.asarray(a[3].pipeline_state.data.qpos), first)
    assert not np.array_equal(np.asarray(a[2].pipeline_state.data.qpos), first)
    # reset(rng) without a trial draws one of the suite's trials.
    assert set(np.asarray(a[0].info["trial_id"])) <= set(range(96))
    assert a[0].obs["proprio"].shape == (2, 8)
    # reset computes the poses alone (env.poses), not mjx.forward: its poses are forward's, and the first step
    # from it is bit for bit the step from a fully forwarded state, since mjx.step recomputes the rest.
    data = a[0].pipeline_state.data
    forwarded = jax.jit(jax.vmap(lambda d: mjx.forward(bridge_env.model, d)))(data)
    for name in ("xpos", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat"):
        np.testing.assert_allclose(getattr(data, name), getattr(forwarded, name), atol=1e-6, err_msg=name)
    assert not np.array_equal(np.asarray(data.qacc), np.asarray(forwarded.qacc))  # forward did compute more
    full = step(a[0].replace(pipeline_state=a[0].pipeline_state.replace(data=forwarded)), action)
    for x, y in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(a[1])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _expert_or_random(env):
    """The expert on trials whose ``random`` flag is off, the random policy on the others: both baselines
    in one compiled rollout."""
    expert, rand = rollout.expert_policy(env), rollout.random_policy()

    def step(params, es, state, key):
        by_expert, es = expert.step(params, es, state, key)
        by_chance, _ = rand.step(params, None, state, key)
        return jnp.where(state.pipeline_state.trial["random"][:, None], by_chance, by_expert), es

    return rollout.BatchPolicy(init=expert.init, step=step)


@pytest.mark.slow
def test_bridge_expert_succeeds_and_random_does_not(bridge_env):
    ids = np.asarray([0, 30, 53, 77, 0, 53])  # the expert on one trial per task (both orientations), then random
    chance = np.asarray([False] * 4 + [True] * 2)
    # One trial per batch, as eval.py runs on CPU: each stops at its own 60 or 120 steps, and batching
    # slows XLA's CPU step down (two batches of 3 took 339 s of CI, one at a time 155 s alone). The two
    # filmed runs sit in different batches.
    result = rollout.run_suite(bridge_env, _expert_or_random(bridge_env), trial_ids=ids, batch_size=1,
                               extra={"random": chance}, record=("placed",), record_runs=np.asarray([4, 1]))
    assert result["success"][:4].all() and result["grasp"][:4].all(), result
    assert not result["success"][4:].any()
    # The recorded rows are runs 4 (random: never placed) and 1 (expert: placed), in that order.
    assert result["placed"].shape == (2, 120) and not result["placed"][0].any() and result["placed"][1].any()
    summary = rollout.summarize(bridge_env, {k: v[:4] for k, v in result.items() if k != "placed"})
    assert set(summary) == set(bridge.TASKS) and all(v["trials"] == 1 for v in summary.values())
    with pytest.raises(ValueError, match=r"record_runs=\[6\]; expected indices of runs in \[0, 6\)"):
        rollout.run_suite(bridge_env, rollout.random_policy(), trial_ids=ids, record=("placed",),
                          record_runs=np.asarray([6]))


def test_bad_suite_and_robot_names_are_reported():
    with pytest.raises(ValueError, match="suite 'nope' is unknown"):
        make_task("nope")
    with pytest.raises(ValueError, match="robot 'ur5' is unknown"):
        robots.get_robot("ur5")


def test_bridge_render_matches_mujoco_renderer_and_sees_source_and_target():
    """The suite's own camera on placed trials, as the env renders it: segmentation and depth against
    mujoco.Renderer (EGL), the task's source and target in view, and the observed image. One compiled
    reset and one compiled render serve both trials."""
    from cronus_jax.sim import render
    from cronus_jax.sim.scenes import mujoco_render

    env = ManipulationEnv(make_task("widowx_bridge"), render_images=True, image_size=96)
    m, spec = env.mj_model, env.render_specs[0]
    reset = jax.jit(env.reset)
    seg_and_depth = jax.jit(lambda d: {k: v for k, v in render.render(spec, d).items() if k != "rgb"})
    for tid in (5, 77):
        state = reset(jax.random.PRNGKey(0), env.trial(tid))
        assert state.obs[bridge.CAMERA].shape == (96, 96, 3) and state.obs[bridge.CAMERA].dtype == jnp.uint8
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(state.pipeline_state.data.qpos)
        d.mocap_pos[:] = np.asarray(state.pipeline_state.data.mocap_pos)
        d.mocap_quat[:] = np.asarray(state.pipeline_state.data.mocap_quat)
        mujoco.mj_forward(m, d)
        ours = jax.device_get(seg_and_depth(state.pipeline_state.data))
        _, depth, seg = mujoco_render(m, d, bridge.CAMERA, 96, 96)
        agree = np.mean(ours["segmentation"] == seg)
        assert agree >= 0.98, agree
        both = (seg >= 0) & (ours["segmentation"] == seg)
        assert np.median(np.abs(ours["depth"][both] - depth[both])) < 1e-3
        task = int(env.task.trials["task"][tid])
        visible = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in np.unique(ours["segmentation"]) if g >= 0}
        assert bridge.SOURCES[task].geoms[0][0] in visible, visible
        assert any(g[0] in visible for g in bridge.TARGETS[task].geoms), visible
