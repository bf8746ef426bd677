"""Evaluation entry point: batched MJX rollouts of a policy, with SimplerEnv-OR disturbances.

Neither the simulator nor the rollout loop exists yet; until they do, this command says so and exits
with status 2 rather than reporting made-up success rates.
"""

import sys

MESSAGE = """eval.py: evaluation is not implemented yet (it needs the open "Simulation" and "Evaluation"
issues: MJX environments, the renderer and the policy-in-the-loop rollout).
The policy step itself exists: cronus_jax.model.cronus.policy_step, exercised by
    python -m cronus_jax.tools.forward --config configs/post_train.py:tiny"""

if __name__ == "__main__":
    print(MESSAGE, file=sys.stderr)
    sys.exit(2)
