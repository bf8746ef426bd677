"""Manipulation environments in brax's ``Env``/``State`` form over MJX.

``State`` has brax's fields (``pipeline_state, obs, reward, done, metrics, info``) and
``ManipulationEnv`` brax's interface (``reset``, ``step``, ``observation_size``, ``action_size``,
``backend``, ``unwrapped``), so brax's wrappers take it as it is (tests/test_sim.py runs them) while the
environment itself needs no brax, whose import pulls in mesh tools the accelerator images lack.

``reset(rng, trial)`` and ``step(state, action)`` are pure and jittable; a batch is ``jax.vmap`` (or
brax's ``VmapWrapper``). ``reset(rng)`` without a trial draws one of the suite's trials from ``rng``, so
brax's wrappers, which call ``reset(rng)``, work unchanged. Everything that must reset with the
episode (MJX data, controller targets, the trial, episode flags) lives in ``State.pipeline_state``,
which is what brax's ``AutoResetWrapper`` restores.

Observation: ``{camera name: uint8 (H, W, 3)} | {"proprio": (8,) tool xyz, tool rpy (relative to home), gripper closure
(0 open .. 1 closed), gripper command}`` (images only with ``render=True``). ``info`` carries
``success`` and ``grasp`` (ever, this episode), ``placed``/``grasped`` (this step), ``task`` and
``trial_id``. ``done`` turns on after the trial's episode length.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from cronus_jax.sim import control, render
from cronus_jax.sim.robots import Robot


def poses(model: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The poses a reset observes (bodies, geoms, sites, cameras) from ``qpos`` and the mocap bodies.

    Not ``mjx.forward``: contacts, constraints and dynamics are what every ``mjx.step`` computes afresh from
    ``qpos`` and ``qvel`` before it integrates, so the first step is the same without them, and skipping them
    halves the physics a compiled rollout holds (its reset and its step each had a whole ``forward``)."""
    return mjx.camlight(model, mjx.com_pos(model, mjx.kinematics(model, d)))


@struct.dataclass
class State:
    """brax.envs.base.State's fields."""

    pipeline_state: Any
    obs: Any
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


@struct.dataclass
class SimState:
    data: mjx.Data
    control: control.ControlState
    trial: dict
    step: jax.Array  # control steps taken this episode
    success: jax.Array  # ever placed this episode
    grasp: jax.Array  # ever grasped this episode
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class Task:
    """What a suite gives the environment (all functions pure, jittable, over one trial)."""

    name: str
    robot: Robot
    model: mujoco.MjModel
    trials: dict  # name -> (n_trials, ...) arrays
    instructions: tuple[str, ...]  # per task id
    task_names: tuple[str, ...]
    cameras: tuple[str, ...]
    place: Callable  # (qpos0, mocap_pos0, mocap_quat0, trial) -> (qpos, mocap_pos, mocap_quat)
    evaluate: Callable  # (data, trial) -> {"grasped", "placed"}
    privileged: Callable  # (data, trial) -> dict for scripted experts
    workspace: tuple = ((0.05, -0.35, 0.0), (0.55, 0.35, 0.35))
    base_qpos: np.ndarray | None = None
    base_mocap: tuple | None = None
    # (count, seed, tasks=None, start=0) -> trials in ``trials``' keys, none of them one of ``trials``: layouts to
    # demonstrate on without demonstrating on the test set (None: the suite has none)
    demonstration_trials: Callable | None = None

    def draw_demonstration_trials(self, count: int, seed: int, tasks: tuple[int, ...] | None = None,
                                  start: int = 0) -> dict:
        """The suite's demonstration trials ``start .. start + count`` of the stream `seed`, over task ids
        `tasks` (default: all); a ValueError for a suite that has none."""
        if self.demonstration_trials is None:
            raise ValueError(f"suite {self.name!r} has no demonstration trials; expected its Task to set "
                             "demonstration_trials (only its evaluation trials exist).")
        return self.demonstration_trials(count, seed, tasks=tasks, start=start)


class ManipulationEnv:
    def __init__(self, task: Task, render_images: bool = True, image_size: int = 224, shadows: bool = False):
        self.task = task
        m = task.model
        self.mj_model = m
        self.model = jax.device_put(mjx.put_model(m))
        self.controller = control.Controller.build(m, task.robot, workspace=task.workspace)
        self.render_images = render_images
        self.image_size = int(image_size)
        self.render_specs = tuple(render.RenderSpec.from_model(m, camera=cam, height=image_size, width=image_size,
                                                               shadows=shadows, unsupported="raise")
                                  for cam in task.cameras) if render_images else ()
        qpos0 = task.base_qpos if task.base_qpos is not None else m.qpos0
        qpos0 = np.asarray(qpos0, np.float64).copy()
        qpos0[list(self.controller.arm_qpos)] = task.robot.home
        qpos0[list(self.controller.finger_qpos)] = task.robot.finger_open
        self._qpos0 = jnp.asarray(qpos0, jnp.float32)
        mocap = task.base_mocap or (m.body_pos[m.body_mocapid >= 0], m.body_quat[m.body_mocapid >= 0])
        self._mocap0 = tuple(jnp.asarray(x, jnp.float32) for x in mocap)
        self._data0 = jax.device_put(mjx.make_data(self.model))
        self._trials = {k: jnp.asarray(v) for k, v in task.trials.items()}
        self.num_trials = int(len(task.trials["task"]))

    # --- brax Env interface -------------------------------------------------------------------
    @property
    def observation_size(self) -> dict:
        size = {"proprio": (8,)}
        for cam in self.task.cameras if self.render_images else ():
            size[cam] = (self.image_size, self.image_size, 3)
        return size

    @property
    def action_size(self) -> int:
        return 7

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self) -> "ManipulationEnv":
        return self

    def trial(self, index) -> dict:
        """Trial `index` of the suite as a pytree (indexing is traceable)."""
        return jax.tree_util.tree_map(lambda x: x[index], self._trials)

    def reset(self, rng: jax.Array, trial: dict | None = None) -> State:
        if trial is None:
            rng, pick = jax.random.split(rng)
            trial = self.trial(jax.random.randint(pick, (), 0, self.num_trials))
        qpos, mocap_pos, mocap_quat = self.task.place(self._qpos0, *self._mocap0, trial)
        d = self._data0.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        d = poses(self.model, d)
        cs = control.init_control(self.controller, d)
        d = control.set_ctrl(self.controller, d, cs)
        zero = jnp.zeros((), bool)
        ps = SimState(data=d, control=cs, trial=trial, step=jnp.zeros((), jnp.int32), success=zero, grasp=zero, key=rng)
        flags = {"grasped": zero, "placed": zero}
        return State(pipeline_state=ps, obs=self._observe(ps), reward=jnp.zeros(()), done=jnp.zeros(()),
                     metrics={"success": jnp.zeros(()), "grasp": jnp.zeros(())}, info=self._info(ps, flags))

    def step(self, state: State, action: jax.Array) -> State:
        ps = state.pipeline_state
        d, cs = control.control_step(self.controller, self.model, ps.data, ps.control, action)
        live = ps.step < ps.trial["episode_steps"]  # flags freeze once the episode is over
        flags = jax.tree_util.tree_map(lambda f: f & live, self.task.evaluate(d, ps.trial))
        ps = ps.replace(data=d, control=cs, step=ps.step + 1, success=ps.success | flags["placed"],
                        grasp=ps.grasp | flags["grasped"])
        done = (ps.step >= ps.trial["episode_steps"]).astype(jnp.float32)
        return state.replace(pipeline_state=ps, obs=self._observe(ps), reward=flags["placed"].astype(jnp.float32),
                             done=done, metrics={"success": ps.success.astype(jnp.float32),
                                                 "grasp": ps.grasp.astype(jnp.float32)},
                             info={**state.info, **self._info(ps, flags)})

    # --- helpers ------------------------------------------------------------------------------
    def _info(self, ps: SimState, flags: dict) -> dict:
        return {"success": ps.success, "grasp": ps.grasp, "placed": flags["placed"], "grasped": flags["grasped"],
                "task": ps.trial["task"], "trial_id": ps.trial["trial_id"]}

    def proprio(self, ps: SimState) -> jax.Array:
        c = self.controller
        pos, rot = control.tool_pose(c, ps.data)
        fingers = ps.data.qpos[np.asarray(c.finger_qpos)]
        r = c.robot
        closure = jnp.clip((jnp.mean(fingers) - r.finger_open) / (r.finger_closed - r.finger_open), 0.0, 1.0)
        return jnp.concatenate([pos, control.tool_rpy(c, rot), closure[None], ps.control.closedness[None]])

    def images(self, ps: SimState) -> dict[str, jax.Array]:
        return {spec.camera_name: render.render(spec, ps.data)["rgb"] for spec in self.render_specs}

    def _observe(self, ps: SimState) -> dict[str, jax.Array]:
        return {"proprio": self.proprio(ps), **self.images(ps)}

    def privileged(self, state: State) -> dict[str, Any]:
        ps = state.pipeline_state
        pos, rot = control.tool_pose(self.controller, ps.data)
        return {**self.task.privileged(ps.data, ps.trial), "tool_pos": pos, "tool_rot": rot,
                "target_tool_pos": ps.control.target_pos, "closedness": ps.control.closedness}
