"""Policy-in-the-loop throughput: batched Bridge rollouts where every control step renders the camera,
applies a SimplerEnv-OR disturbance, runs the policy step (backbone + FIFO, DDIM 10 + guidance,
ensemble), post-processes the gripper and steps the physics; against the same rollout with the scripted
expert as the baseline, which renders and disturbs the same frames and reads them (`sim.reading_frames`)
but runs no network.

    python bench/eval.py                                       # CPU: tiny model, batches 1,4,8
    python bench/eval.py --variant qwen05b --batches 64,256 --out out.json     # GPU, random bf16 weights

Reports env steps/s and trials/min, a trial being the suite's 60 control steps (eggplant's 120 count
double), as eval.py's SimplerEnv-OR sweep would spend them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import random_params  # noqa: E402
from report import print_table, write_result  # noqa: E402
from sim import reading_expert, time_rollout  # noqa: E402

from cronus_jax.model.config import ATTENTION_CHOICES  # noqa: E402
from cronus_jax.model.layers import Implementation  # noqa: E402

TRIAL_STEPS = 60
TABLE = [("policy", "policy", "8"), ("batch", "batch", "6d"), ("env steps/s", "env_steps_per_s", "12.1f"),
         ("trials/min", "trials_per_min", "11.2f"), ("first call s", "first_call_s", "13.1f")]


def learned(env, variant: str, attention: str):
    """(the rollout policy of `variant` with random weights, the backbone attention it resolved `attention` to)"""
    from cronus_jax import text
    from cronus_jax.evaluation import policy_loop
    from cronus_jax.model import cronus
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset
    from cronus_jax.inference.policy import Policy

    config = CronusConfig.from_dict(model_preset(variant))
    dtype = jnp.float32 if variant == "tiny" else jnp.bfloat16
    params = random_params(cronus.CronusVLA(config, Implementation(dtype)), dtype)
    policy = Policy(config, params, text.ByteTokenizer(), "bytes", None, dtype=dtype, attention=attention)
    return policy_loop.learned_policy(policy, env), policy.attention


def main() -> None:
    from cronus_jax import robustness
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset
    from cronus_jax.sim.env import ManipulationEnv
    from cronus_jax.sim.tasks import make_task

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", "--config", default="tiny", help="model preset (tiny, qwen05b, llama7b)")
    p.add_argument("--batches", default="1,4,8")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--disturbance", default="gaussian_noise:1:1", help="'<type>:<ratio>' for every trial, or 'clean'")
    p.add_argument("--policies", default="expert,learned")
    p.add_argument("--attention", default="auto", choices=ATTENTION_CHOICES,
                   help="the learned policy's backbone attention (auto: cuDNN's on an NVIDIA GPU, else XLA's)")
    p.add_argument("--out", "--json", dest="out", default=None, help="also write the rows to this JSON file")
    a = p.parse_args()
    image_size = CronusConfig.from_dict(model_preset(a.variant)).image_size
    env = ManipulationEnv(make_task("widowx_bridge"), render_images=True, image_size=image_size)
    setting = robustness.parse_settings(a.disturbance)[0]

    def learned_entry():
        policy, attention = learned(env, a.variant, a.attention)
        return policy, (), attention

    # (policy, what to record, its backbone attention); the network itself reads the frames it is given.
    policies = {"expert": lambda: (*reading_expert(env, disturb=True), None), "learned": learned_entry}
    rows = []
    for name in a.policies.split(","):
        policy, record, attention = policies[name]()
        for b in (int(x) for x in a.batches.split(",")):
            trials = [robustness.Trial("carrot_on_plate", setting, e) for e in range(b)]
            extra = {"disturbance": robustness.trial_configs(trials)}
            row = {"policy": name, "variant": a.variant if name == "learned" else None, "disturbance": setting.name,
                   "image_size": image_size, "attention": attention,
                   **time_rollout(env, policy, b, a.steps, a.repeats, extra, record)}
            row["trials_per_min"] = 60 * row["env_steps_per_s"] / TRIAL_STEPS
            rows.append(row)
            print(json.dumps(row), flush=True)
    print_table(rows, TABLE)
    write_result(a.out, {"rows": rows})


if __name__ == "__main__":
    main()
