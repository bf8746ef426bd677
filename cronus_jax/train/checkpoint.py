"""orbax checkpoints of a training run: the train state, the (EMA) params on their own, and assets.

    WORKDIR/checkpoints/<step>/state    the whole TrainState (resume)
    WORKDIR/checkpoints/<step>/params   the parameters to serve or to start a later stage from (EMA if on)
    WORKDIR/checkpoints/<step>/assets   JSON: config, dataset statistics, tokenizer description

orbax writes each step into a temporary directory and renames it when complete, so an interrupted save
never replaces a good checkpoint. Kept: the last `keep_last`, plus every `keep_every`-th step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

ITEMS = ("state", "params", "assets")


def manager(workdir: str | Path, keep_last: int, keep_every: int | None) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep_last, keep_period=keep_every, create=True,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(workdir).absolute() / "checkpoints", options=options, item_names=ITEMS)


def save(mgr: ocp.CheckpointManager, step: int, state: Any, assets: dict[str, Any]) -> None:
    params = state.ema if state.ema is not None else state.params
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           params=ocp.args.StandardSave(params),
                                           assets=ocp.args.JsonSave(assets)), force=True)
    mgr.wait_until_finished()


def restore_state(mgr: ocp.CheckpointManager, abstract_state: Any, step: int | None = None) -> tuple[int, Any]:
    """The latest (or given) step's TrainState, laid out as `abstract_state`'s shardings say."""
    step = mgr.latest_step() if step is None else step
    restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state)))
    return step, restored["state"]


def restore_params(checkpoint_dir: str | Path) -> tuple[Any, dict[str, Any]]:
    """(params as stored, assets) of the latest step of a training workdir, for a later stage or export."""
    root = Path(checkpoint_dir).absolute()  # orbax refuses relative paths
    mgr = ocp.CheckpointManager(root / "checkpoints" if (root / "checkpoints").is_dir() else root,
                                item_names=ITEMS, options=ocp.CheckpointManagerOptions(read_only=True))
    step = mgr.latest_step()
    if step is None:
        raise FileNotFoundError(f"{checkpoint_dir} holds no checkpoint; expected a training workdir.")
    # onto this process's first device, whatever mesh wrote it (8 GPUs -> 1, 2 processes -> 1)
    stored = ocp.StandardCheckpointHandler().metadata(Path(mgr.directory) / str(step) / "params").tree
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree_util.tree_map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), stored)
    restored = mgr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(target),
                                                         assets=ocp.args.JsonRestore()))
    return restored["params"], restored["assets"]
