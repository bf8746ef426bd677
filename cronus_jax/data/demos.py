"""The embedded default dataset: scripted-expert demonstrations from the MJX simulator, generated on first
use and cached, so `train.py --config configs/post_train.py:tiny` needs no download.

The cache key names everything that shapes the data (suite, tasks, episodes, image size, seed, steps, which
trials, diverse or not), so a changed setting generates a new set and an unchanged one is reused. A set is
generated into a temporary directory and renamed into place only when complete: an interrupted run never leaves
a half-written dataset that a later run would take for a good one.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from cronus_jax.data import oxe
from cronus_jax.model.config import ConfigError

DEFAULT_ROOT = "~/.cache/cronus_jax/demos"
COMPLETE = "dataset_statistics.json"  # the writer's last file


def cache_key(suite: str, tasks: tuple[str, ...], episodes: int, image_size: int, seed: int, max_steps: int,
              trials: str = "evaluation", diverse: bool = False) -> str:
    """The defaults add nothing, so the sets cached before `trials` and `diverse` existed keep their names."""
    return (f"{suite}-{'+'.join(tasks) if tasks else 'all'}-{episodes}ep-{image_size}px-seed{seed}"
            f"{f'-{max_steps}steps' if max_steps else ''}{'' if trials == 'evaluation' else f'-{trials}'}"
            f"{'-diverse' if diverse else ''}")


def dataset_dir(root: Path, suite: str) -> Path | None:
    """The finished dataset directory under `root` (root/<name>/<version>/), or None."""
    name = root / oxe.generated_dataset_name(suite)
    versions = sorted(p for p in name.glob("*") if (p / COMPLETE).is_file()) if name.is_dir() else []
    return versions[-1] if versions else None


def _batch_size(episodes: int) -> int:
    """Off CPU, one batch with room for the few trials an expert fails (spoon: 2 of 24)."""
    from cronus_jax.sim.rollout import default_batch_size

    return default_batch_size(min(episodes + max(2, episodes // 4), 64))


def check_request(episodes: int, image_size: int, trials: str, diverse: bool) -> None:
    """Raise a one-sentence ConfigError naming the data.* field of a demonstration set that cannot be made."""
    from cronus_jax.data.generate import TRIAL_SETS

    if trials not in TRIAL_SETS:
        raise ConfigError(f"data.sim_trials={trials!r}; expected one of {', '.join(TRIAL_SETS)}.")
    if not isinstance(diverse, bool):
        raise ConfigError(f"data.sim_diverse={diverse!r}; expected True or False.")
    if episodes < 1:
        raise ConfigError(f"data.episodes={episodes} must be >= 1 for data.source='sim'.")
    if image_size < 16:
        raise ConfigError(f"data.sim_image_size={image_size} must be >= 16.")


def ensure_demos(root: str, suite: str, tasks: tuple[str, ...], episodes: int, image_size: int, seed: int = 0,
                 max_steps: int = 0, trials: str = "evaluation", diverse: bool = False) -> tuple[str, str]:
    """-> (data dir, dataset name) of the cached set, generating it first if it is not there yet. `trials`
    ("evaluation" or "demonstration") and `diverse` are ``generate``'s."""
    check_request(episodes, image_size, trials, diverse)
    base = Path(os.path.expanduser(root or DEFAULT_ROOT))
    target = base / cache_key(suite, tasks, episodes, image_size, seed, max_steps, trials, diverse)
    name = oxe.generated_dataset_name(suite)
    if dataset_dir(target, suite) is None:
        from cronus_jax.data.generate import generate

        print(f"generating {episodes} expert demonstrations of {suite} at {image_size} px (once; cached in "
              f"{target})", file=sys.stderr, flush=True)
        partial = target.with_name(f"{target.name}.partial-{os.getpid()}")
        shutil.rmtree(partial, ignore_errors=True)
        try:
            try:
                generate(suite, episodes, str(partial), seed=seed, image_size=image_size, tasks=tasks or None,
                         batch_size=_batch_size(episodes), max_steps=max_steps or None, trials=trials,
                         diverse=diverse)
            except ValueError as e:  # an unknown suite or task
                raise ConfigError(f"data.sim_suite={suite!r} / data.sim_tasks={','.join(tasks)!r}: {e}") from None
            try:
                partial.rename(target)
            except OSError:  # another process finished the same set first; theirs is as good
                if dataset_dir(target, suite) is None:
                    raise
        finally:
            shutil.rmtree(partial, ignore_errors=True)
    return str(target), name
