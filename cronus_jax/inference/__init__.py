"""What one control step of a trained policy is, apart from the networks and losses (`cronus_jax.model`).

| module | what lives there |
| --- | --- |
| `policy` | `Policy`: load a bundle or workdir, `step(image, instruction) -> action`; `Episode`, one caller's history |
| `step` | the pure step on a batch of episodes: FIFO of past features, DDIM with guidance, ensemble or chunk |
| `settings` | `InferenceSettings` (how it acts), `PolicyOptions`, and the flags `eval.py` and the server share |
| `actions` | the adaptive ensemble over recent chunks, and (un)normalisation with dataset statistics |
| `statistics` | which dataset's statistics unnormalise a checkpoint's actions (`unnorm_key`) |
| `frames` | camera frames -> the model's: the training resize and the evaluation centre crop |
| `compile` | XLA's GPU options, hoisted weights, the backbone attention for this device |
| `server` | the policy server (`python -m cronus_jax.inference.server`) and its client |
"""

_PUBLIC = {"Policy": "policy", "Episode": "policy", "InferenceSettings": "settings", "PolicyOptions": "settings",
           "PolicyClient": "server"}


def __getattr__(name: str):
    """`from cronus_jax.inference import Policy`, imported on first use: importing the package imports no JAX, so
    the server's entry point can set JAX's flags first."""
    if name not in _PUBLIC:
        raise AttributeError(f"module 'cronus_jax.inference' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"cronus_jax.inference.{_PUBLIC[name]}"), name)
