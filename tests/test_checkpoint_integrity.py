"""Checkpoints that survive their run being killed: train.py killed with SIGKILL in the middle of a save resumes
from the last complete step, exactly as an uninterrupted run from that step; and a checkpoint with a damaged file
is refused in one sentence that names the file, with nothing on disk changed."""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_train import _assert_trees_equal, _config, _env, _restore

from cronus_jax.train import checkpoint
from cronus_jax.train.loop import setup, train

ROOT = Path(__file__).resolve().parents[1]
TMP_SUFFIX = ".orbax-checkpoint-tmp"  # orbax's name for a step still being written (orbax/_src/path/atomicity.py)
KEEP_ALL = 100
RUN = ["train.py", "--config", "configs/post_train.py:tiny", "--noprogress", "--config.train.steps=1000",
       "--config.train.checkpoint_every=1", f"--config.train.keep_last={KEEP_ALL}", "--config.data.source=synthetic",
       "--config.data.batch_size=2", "--config.data.episodes=4", "--config.data.episode_length=6"]


def _config_of_the_run(steps):
    """RUN's settings, in process (the step count does not enter the constant learning rate)."""
    return _config(steps=steps, checkpoint_every=1, keep_last=KEEP_ALL)


def _save_in_progress(checkpoints: Path) -> Path | None:
    """orbax's temporary directory of a save that has written array data but is not finalized, once a complete
    step exists beside it; None otherwise."""
    try:
        entries = list(checkpoints.iterdir())
        if not any(p.name.isdigit() for p in entries):
            return None
        return next((p for p in entries if p.name.endswith(TMP_SUFFIX) and any(
            f.is_file() for f in p.rglob("d/*"))), None)
    except FileNotFoundError:  # the run renamed or created a directory while it was being listed
        return None


def _files(directory: Path) -> dict[str, bytes]:
    return {p.relative_to(directory).as_posix(): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """train.py sent SIGKILL while a save is half written -> (workdir, last complete step, the partial directory).
    Each candidate moment is frozen with SIGSTOP and looked at again first, so the kill always lands inside a
    save (when that save had finished in between, the run goes on to the next one)."""
    workdir = tmp_path_factory.mktemp("killed") / "run"
    checkpoints = workdir / "checkpoints"
    with open(workdir.parent / "stdout", "w") as out, open(workdir.parent / "stderr", "w") as err:
        proc = subprocess.Popen([sys.executable, *RUN, "--workdir", str(workdir)], cwd=ROOT, env=_env(), stdout=out,
                                stderr=err)
        deadline = time.time() + 600
        while proc.poll() is None and time.time() < deadline:
            if _save_in_progress(checkpoints):
                os.kill(proc.pid, signal.SIGSTOP)
                if _save_in_progress(checkpoints):
                    os.kill(proc.pid, signal.SIGKILL)
                    break
                os.kill(proc.pid, signal.SIGCONT)
            time.sleep(0.002)
        else:
            proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, (workdir.parent / "stderr").read_text()[-3000:]
    complete = max(int(p.name) for p in checkpoints.iterdir() if p.name.isdigit())
    partial = _save_in_progress(checkpoints)
    assert partial is not None and partial.name == f"{complete + 1}{TMP_SUFFIX}"
    return workdir, complete, partial


def test_a_killed_save_leaves_a_temporary_directory_that_the_next_manager_deletes(killed_run, tmp_path):
    """orbax writes `<step>.orbax-checkpoint-tmp/` (items in `<item>.orbax-checkpoint-tmp/`), writes
    commit_success.txt last and renames: the killed save has no commit file and no `<step>/`, the last complete
    step is the latest, and opening the run's manager deletes the rest of the killed save."""
    workdir, complete, partial = killed_run
    assert not (partial / "commit_success.txt").exists()
    assert not (workdir / "checkpoints" / str(complete + 1)).exists()
    assert (workdir / "checkpoints" / str(complete) / "commit_success.txt").is_file()
    assert (workdir / "checkpoints" / str(complete) / checkpoint.CHECKSUMS).is_file()
    copy = tmp_path / "run"
    shutil.copytree(workdir, copy)
    mgr = checkpoint.manager(copy, KEEP_ALL, None)
    assert mgr.latest_step() == complete
    deadline = time.time() + 60  # orbax deletes in the background; the manager's first save waits for it
    while (copy / "checkpoints" / partial.name).exists() and time.time() < deadline:
        time.sleep(0.05)
    mgr.close()
    assert sorted(p.name for p in (copy / "checkpoints").iterdir()) == [str(s) for s in range(1, complete + 1)]


def test_a_run_killed_inside_a_save_resumes_like_an_uninterrupted_run_from_the_last_complete_step(killed_run,
                                                                                                 tmp_path):
    workdir, complete, _ = killed_run
    resumed, uninterrupted = tmp_path / "resumed", tmp_path / "uninterrupted"
    shutil.copytree(workdir, resumed)
    shutil.copytree(workdir / "checkpoints" / str(complete), uninterrupted / "checkpoints" / str(complete))
    target = complete + 1  # the step whose save was killed
    train(_config_of_the_run(target), resumed, progress=False)
    train(_config_of_the_run(target), uninterrupted, progress=False)
    assert sorted(p.name for p in (resumed / "checkpoints").iterdir()) == [str(s) for s in range(1, target + 1)]
    (step_a, a), (step_b, b) = _restore(resumed), _restore(uninterrupted)
    assert step_a == step_b == int(a.step) == int(b.step) == target
    for x, y in ((a.params, b.params), (a.opt_state, b.opt_state), (a.rng, b.rng)):
        _assert_trees_equal(x, y)


def _largest_array_file(step: Path, item: str) -> Path:
    return max((step / item / "ocdbt.process_0" / "d").iterdir(), key=lambda p: p.stat().st_size)


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _change_one_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


TRUNCATED = r"has \d+ bytes where the save wrote \d+ \(truncated or overwritten\)"
DAMAGE = {  # what is done to a complete step -> (the file damaged, what the refusal says of it)
    "truncated array file": lambda step: (_largest_array_file(step, "state"), _truncate, TRUNCATED),
    "one byte changed": lambda step: (_largest_array_file(step, "state"), _change_one_byte,
                                      r"does not hold the bytes the save wrote \(CRC-32 [0-9a-f]{8}, "
                                      r"saved [0-9a-f]{8}\)"),
    "missing array file": lambda step: (_largest_array_file(step, "state"), Path.unlink, "is missing"),
    "truncated metadata": lambda step: (step / "state" / "_METADATA", _truncate, TRUNCATED),
}


@pytest.fixture(scope="module")
def abstract_state():
    return setup(_config_of_the_run(1)).abstract_state


def _copy_of_the_complete_step(killed_run, tmp_path) -> tuple[Path, int, Path]:
    workdir, complete, _ = killed_run
    step = tmp_path / "checkpoints" / str(complete)
    shutil.copytree(workdir / "checkpoints" / str(complete), step)
    return tmp_path, complete, step


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_checkpoint_file_is_refused_in_one_sentence_naming_it(killed_run, abstract_state, tmp_path, damage):
    workdir, complete, step = _copy_of_the_complete_step(killed_run, tmp_path)
    path, act, says = DAMAGE[damage](step)
    act(path)
    with pytest.raises(checkpoint.CheckpointError) as info:
        checkpoint.restore_state(checkpoint.manager(workdir, KEEP_ALL, None), abstract_state)
    sentence = (re.escape(f"checkpoint file {path} ") + says +
                re.escape(f"; the checkpoint of step {complete} cannot be restored (no earlier step is kept)."))
    assert re.fullmatch(sentence, str(info.value)), str(info.value)


def test_training_and_export_refuse_a_damaged_step_and_change_nothing(killed_run, tmp_path):
    workdir, complete, step = _copy_of_the_complete_step(killed_run, tmp_path)
    for item in ("state", "params"):
        _change_one_byte(_largest_array_file(step, item))
    before = _files(workdir)
    with pytest.raises(checkpoint.CheckpointError, match=rf"^checkpoint file {step}/state/ocdbt.process_0/d/\w+ "):
        train(_config_of_the_run(complete + 1), workdir, progress=False)
    with pytest.raises(checkpoint.CheckpointError, match=rf"^checkpoint file {step}/params/ocdbt.process_0/d/\w+ "):
        checkpoint.restore_params(workdir)
    assert _files(workdir) == before


def test_the_refusal_names_the_step_to_resume_from(killed_run, abstract_state, tmp_path):
    workdir, complete, step = _copy_of_the_complete_step(killed_run, tmp_path)
    later = step.with_name(str(complete + 1))
    shutil.copytree(step, later)
    (later / checkpoint.CHECKSUMS).write_text("{")
    with pytest.raises(checkpoint.CheckpointError) as info:
        checkpoint.restore_state(checkpoint.manager(workdir, KEEP_ALL, None), abstract_state)
    assert str(info.value) == (f"checkpoint file {later / checkpoint.CHECKSUMS} is not the checksum list a save "
                               f"writes (JSONDecodeError); the checkpoint of step {complete + 1} cannot be restored "
                               f"(remove {later} to resume from step {complete}).")


def test_a_step_without_checksums_is_restored_unchecked(killed_run, abstract_state, tmp_path):
    """What a save wrote before checksums existed, or one killed between orbax's rename and the checksums."""
    workdir, complete, step = _copy_of_the_complete_step(killed_run, tmp_path)
    checked = checkpoint.restore_state(checkpoint.manager(workdir, KEEP_ALL, None), abstract_state)
    (step / checkpoint.CHECKSUMS).unlink()
    unchecked = checkpoint.restore_state(checkpoint.manager(workdir, KEEP_ALL, None), abstract_state)
    assert checked[0] == unchecked[0] == complete
    _assert_trees_equal(checked[1], unchecked[1])
