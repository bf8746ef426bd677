"""Environment throughput of the Bridge suite: control steps per second (each = IK + 40 physics substeps
at 5 Hz), with and without rendering the 3rd-person camera, at several batch sizes.

    python bench/sim.py                                  # batches 1, 8, 32; 224x224 images
    python bench/sim.py --batches 64,256,1024 --out out.json
    python bench/sim.py --no_render --batches 24 --batched_physics   # the CPU stall, stopped by the watchdog

One jitted program per (batch, render) runs `--steps` control steps (`rollout.make_rollout`'s loop of the
vmapped env step) under the scripted expert, so contacts and grasps happen as in a real rollout. With
rendering, every frame is also read back (`reading_frames`): the expert itself never looks at the images,
and XLA drops work whose result nobody reads. The first call compiles; the median of `--repeats` timed
calls after it is reported.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from report import print_table, write_result

TABLE = [("render", lambda r: str(r["render"]), "6"), ("batch", "batch", "6d"),
         ("env steps/s", "env_steps_per_s", "12.1f"), ("physics steps/s", "physics_steps_per_s", "16.1f"),
         ("first call s", "first_call_s", "13.1f")]


def reading_frames(policy, env, disturb: bool = False):
    """`policy` acting as it does, plus every step's camera frames read: each trial's mean pixel over its
    cameras, recorded as `frame_mean` (B,) so the rendering stays in the compiled program. With `disturb`,
    the first camera's frames (the ones a learned policy sees) are first disturbed by the trials'
    `"disturbance"`, as `policy_loop.learned_policy` does."""
    from cronus_jax import robustness
    from cronus_jax.sim.rollout import BatchPolicy

    frame_shape = (env.image_size, env.image_size, 3)

    def init(batch: int):
        return policy.init(batch), robustness.init_state(frame_shape, batch), jnp.zeros((batch,), jnp.float32)

    def step(params, ps, state, key):
        inner, frames, _ = ps
        actions, inner = policy.step(params, inner, state, key)
        mean = 0.0
        for i, camera in enumerate(env.task.cameras):
            images = state.obs[camera]
            if disturb and i == 0:
                images, frames = jax.vmap(robustness.disturb)(images, state.pipeline_state.trial["disturbance"],
                                                              frames, state.pipeline_state.step)
            mean = mean + jnp.mean(images, axis=(1, 2, 3), dtype=jnp.float32) / len(env.task.cameras)
        return actions, (inner, frames, mean)

    return BatchPolicy(init=init, step=step, record=lambda ps: {"frame_mean": ps[2]}, params=policy.params)


def reading_expert(env, disturb: bool = False):
    """The rendered baseline of both benches: the scripted expert reading every frame (`reading_frames`),
    and the names to record so that its reads, and with them the rendering, stay in the compiled program."""
    from cronus_jax.sim import rollout

    return reading_frames(rollout.expert_policy(env), env, disturb), ("frame_mean",)


def frames_kept(hlo_text: str, batch: int, image_size: int) -> bool:
    """Whether the compiled rollout holds the batch's frames, as (B, S, S, 3) or (B, S*S, 3). A policy that
    never reads its images (the scripted expert without `reading_frames`, or with its reads unrecorded)
    lets XLA drop the rendering, and the row then times physics only."""
    s = image_size
    return bool(re.search(rf"\[{batch},({s},{s}|{s * s}),3\]", hlo_text))


def time_rollout(env, policy, batch: int, steps: int, repeats: int, extra: dict | None = None,
                 record: tuple[str, ...] = (), one_by_one: bool | None = None) -> dict:
    """First-call (compile) time and median time of `steps` control steps of `batch` trials, recording
    `record`; `one_by_one` is `rollout.batched_step`'s (see `rollout.make_rollout`)."""
    from cronus_jax.sim import rollout

    ids = np.arange(batch) % env.num_trials
    trials = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[ids]), env.task.trials)
    trials.update(extra or {})
    start = time.perf_counter()
    hlo, run = rollout.make_rollout(env, policy, steps, record, one_by_one=one_by_one).compile_for(trials)
    kept = frames_kept(hlo, batch, env.image_size) if env.render_images else None
    if kept is False:
        print(f"# warning: the compiled rollout of {batch} trials holds no frame: XLA dropped the rendering, "
              "so this row times physics only (wrap the policy in reading_frames and record 'frame_mean').",
              file=sys.stderr, flush=True)
    jax.block_until_ready(run(trials, 0))
    compile_s = time.perf_counter() - start
    times = []
    for r in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run(trials, r + 1))
        times.append(time.perf_counter() - start)
    median = float(np.median(times))
    # Unrounded: at a few steps per second, rounding to a tenth would change the rate by percents.
    return {"batch": batch, "steps": steps, "frames_kept": kept, "first_call_s": compile_s, "median_s": median,
            "env_steps_per_s": batch * steps / median,
            "physics_steps_per_s": batch * steps * env.task.robot.substeps / median}


def measure(batch: int, render_images: bool, steps: int, repeats: int, image_size: int,
            one_by_one: bool | None = None) -> dict:
    from cronus_jax.sim import rollout
    from cronus_jax.sim.env import ManipulationEnv
    from cronus_jax.sim.tasks import make_task

    env = ManipulationEnv(make_task("widowx_bridge"), render_images=render_images, image_size=image_size)
    policy, record = reading_expert(env) if render_images else (rollout.expert_policy(env), ())
    row = time_rollout(env, policy, batch, steps, repeats, record=record, one_by_one=one_by_one)
    return {"render": render_images, "image_size": image_size if render_images else None, **row}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="1,8,32")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--image_size", type=int, default=224)
    p.add_argument("--no_render", action="store_true", help="state only")
    p.add_argument("--render_only", action="store_true", help="with images only")
    p.add_argument("--out", "--json", dest="out", default=None, help="also write the rows to this JSON file")
    p.add_argument("--batched_physics", action="store_true",
                   help="vmap the env step over the whole batch on the CPU too (reproduction: from 19 trials jaxlib's "
                        "batched LAPACK calls can deadlock XLA's CPU pool; the rollout watchdog then stops the run)")
    a = p.parse_args()
    modes = [False] if a.no_render else [True] if a.render_only else [False, True]
    rows = []
    for render_images in modes:
        for b in (int(x) for x in a.batches.split(",")):
            row = measure(b, render_images, a.steps, a.repeats, a.image_size,
                          one_by_one=False if a.batched_physics else None)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print_table(rows, TABLE)
    write_result(a.out, {"rows": rows})


if __name__ == "__main__":
    main()
