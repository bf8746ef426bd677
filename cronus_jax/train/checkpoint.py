"""orbax checkpoints of a training run: the train state, the (EMA) params on their own, and assets.

    WORKDIR/checkpoints/<step>/state           the whole TrainState (resume)
    WORKDIR/checkpoints/<step>/params          the parameters to serve or to start a later stage from (EMA if on)
    WORKDIR/checkpoints/<step>/assets          JSON: config, dataset statistics, tokenizer description
    WORKDIR/checkpoints/<step>/checksums.json  every file's size and CRC-32, written once the step is complete

orbax writes each step into `<step>.orbax-checkpoint-tmp/` and renames it to `<step>/` only when every file is
written, so a run killed in the middle of a save leaves that temporary directory, which no restore takes for a
checkpoint; the next run's manager deletes it. Kept: the last `keep_last`, plus every `keep_every`-th step.

orbax itself reads a changed byte of an array file without complaint, so every restore first compares the files
it reads with `checksums.json` and refuses a missing, truncated or altered one in one sentence that names it. A
step without `checksums.json` (written before checksums were, or by a run killed between orbax's rename and the
checksums) is restored unchecked.
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from cronus_jax.model.config import ConfigError

ITEMS = ("state", "params", "assets")
CHECKSUMS = "checksums.json"
_CHUNK = 1 << 24  # bytes read at a time while checksumming


class CheckpointError(ConfigError):
    """A checkpoint on disk is damaged; the message names the file and the step. (A ConfigError, so the
    command-line tools report it in one line.)"""


def manager(workdir: str | Path, keep_last: int, keep_every: int | None) -> ocp.CheckpointManager:
    """The manager a run saves with; opening it starts deleting the temporary directories of interrupted saves
    (in the background; its first save waits for that)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep_last, keep_period=keep_every, create=True,
                                           enable_async_checkpointing=False, cleanup_tmp_directories=True)
    return ocp.CheckpointManager(Path(workdir).absolute() / "checkpoints", options=options, item_names=ITEMS)


def save(mgr: ocp.CheckpointManager, step: int, state: Any, assets: dict[str, Any]) -> None:
    params = state.ema if state.ema is not None else state.params
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           params=ocp.args.StandardSave(params),
                                           assets=ocp.args.JsonSave(assets)), force=True)
    mgr.wait_until_finished()
    if jax.process_index() == 0:  # every process's files are in place once the save has returned
        write_checksums(step_dir(mgr, step))


def step_dir(mgr: ocp.CheckpointManager, step: int) -> Path:
    return Path(mgr.directory) / str(step)


def file_checksum(path: Path) -> tuple[int, int]:
    """(size in bytes, CRC-32) of one file."""
    crc, size = 0, 0
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            crc, size = zlib.crc32(chunk, crc), size + len(chunk)
    return size, crc


def write_checksums(directory: Path) -> None:
    """`directory/checksums.json`: {relative path: [size, crc32]} of every other file, written atomically."""
    files = {p.relative_to(directory).as_posix(): list(file_checksum(p))
             for p in sorted(directory.rglob("*")) if p.is_file() and p.name != CHECKSUMS}
    partial = directory / f"{CHECKSUMS}.partial"
    with open(partial, "w") as f:
        json.dump({"crc32": files}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, directory / CHECKSUMS)


def verify(mgr: ocp.CheckpointManager, step: int, items: tuple[str, ...]) -> None:
    """Raise one CheckpointError naming the first file of `items` (or of the step itself) that differs from the
    step's `checksums.json`; a step without that file passes unchecked."""
    directory = step_dir(mgr, step)
    listing = directory / CHECKSUMS
    if not listing.is_file():
        return
    earlier = [s for s in mgr.all_steps() if s < step]
    where = (f"the checkpoint of step {step} cannot be restored (" +
             (f"remove {directory} to resume from step {max(earlier)})" if earlier else "no earlier step is kept)"))
    try:
        saved = json.loads(listing.read_text())["crc32"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint file {listing} is not the checksum list a save writes "
                              f"({type(e).__name__}); {where}.") from None
    for name, (size, crc) in sorted(saved.items()):
        if "/" in name and name.split("/", 1)[0] not in items:
            continue  # an item this restore does not read
        problem = _difference(directory / name, size, crc)
        if problem:
            raise CheckpointError(f"checkpoint file {directory / name} {problem}; {where}.")


def _difference(path: Path, size: int, crc: int) -> str:
    """What is wrong with one file against its saved size and CRC-32, or "" when nothing is."""
    if not path.is_file():
        return "is missing"
    found_size, found_crc = file_checksum(path)
    if found_size != size:
        return f"has {found_size} bytes where the save wrote {size} (truncated or overwritten)"
    if found_crc != crc:
        return f"does not hold the bytes the save wrote (CRC-32 {found_crc:08x}, saved {crc:08x})"
    return ""


def restore_state(mgr: ocp.CheckpointManager, abstract_state: Any, step: int | None = None) -> tuple[int, Any]:
    """The latest (or given) step's TrainState, laid out as `abstract_state`'s shardings say, once its files
    match their checksums."""
    step = mgr.latest_step() if step is None else step
    verify(mgr, step, ("state",))
    restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state)))
    return step, restored["state"]


def restore_params(checkpoint_dir: str | Path, step: int | None = None) -> tuple[Any, dict[str, Any]]:
    """(params as stored, assets) of the latest (or given) step of a training workdir, for a later stage, export or
    evaluation, once their files match their checksums."""
    root = Path(checkpoint_dir).absolute()  # orbax refuses relative paths
    mgr = ocp.CheckpointManager(root / "checkpoints" if (root / "checkpoints").is_dir() else root,
                                item_names=ITEMS, options=ocp.CheckpointManagerOptions(read_only=True))
    if step is None:
        step = mgr.latest_step()
        if step is None:
            raise FileNotFoundError(f"{checkpoint_dir} holds no checkpoint; expected a training workdir.")
    elif step not in mgr.all_steps():
        raise FileNotFoundError(f"{checkpoint_dir} holds no checkpoint of step {step}; it holds steps "
                                f"{sorted(mgr.all_steps())}.")
    verify(mgr, step, ("params", "assets"))
    # onto this process's first device, whatever mesh wrote it (8 GPUs -> 1, 2 processes -> 1)
    stored = ocp.StandardCheckpointHandler().metadata(step_dir(mgr, step) / "params").tree
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree_util.tree_map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), stored)
    restored = mgr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(target),
                                                         assets=ocp.args.JsonRestore()))
    return restored["params"], restored["assets"]
