"""The accelerator-resident data path against the RLDS pipeline: the same windows and statistics for the same
episodes, the augmentation ops against TensorFlow and OpenCV, batches as a pure function of (seed, step), the
.npz cache and its errors, and data.sim_reader in the training loop."""

import subprocess
import sys
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax.data import DatasetError, make_source, oxe, resident
from cronus_jax.data.synthetic import canonical_episodes
from cronus_jax.model.config import ConfigError
from cronus_jax.text import ByteTokenizer

ROOT = Path(__file__).resolve().parents[1]
NAME = "sim_widowx_bridge"
STD = oxe.standardization(NAME)
M, K, S = 3, 4, 28


def _episodes():
    """Bridge-layout episodes of 1 (no transition left), 3, 6 and 8 steps, one unlabelled, with some rotation so
    that every action dim moves; frames at the model's size."""
    out = []
    for i, length in enumerate((3, 1, 6, 8, 4)):
        episode = next(canonical_episodes("bridge", 1, length, S, seed=10 + i))
        rng = np.random.default_rng(i)
        state = episode["state"].copy()
        state[:, 3:6] = np.cumsum(rng.normal(0, 0.2, (length, 3)), 0)  # rpy: wrapped deltas after relabelling
        episode = dict(episode, state=state.astype(np.float32), file_path=f"generated/episode_{i:06d}")
        if i == 4:
            episode["instruction"] = ""  # skipped by both paths
        out.append(episode)
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """The episodes written as the generated dataset the RLDS path reads, and the episodes as the resident path
    takes them: with the frames read back from the dataset (JPEG, lossy), so both paths see the same pixels."""
    from cronus_jax.data import writer
    from cronus_jax.data.tf_runtime import tfds

    root = tmp_path_factory.mktemp("resident")
    episodes = _episodes()
    path = writer.write_dataset(episodes, "bridge", root, name=NAME)
    decoded = {}
    for ep in tfds.builder_from_directory(str(path)).as_dataset(split="train"):
        index = int(ep["episode_metadata"]["file_path"].numpy().decode().rsplit("_", 1)[1])
        decoded[index] = np.stack([s["observation"]["image_0"].numpy() for s in ep["steps"]])
    same_pixels = [dict(e, images={"image_0": decoded[i]}) for i, e in enumerate(episodes)]
    return root, same_pixels


def _rlds_epoch(root, tmp, num_frames=M, chunk_length=K):
    """One epoch of the RLDS pipeline without augmentation or shuffling, and its statistics."""
    from cronus_jax.data import pipeline

    spec = pipeline.PipelineSpec(data_dir=str(root), mixture=((NAME, 1.0),), num_frames=num_frames,
                                 chunk_length=chunk_length, image_size=S, shuffle_buffer=1, augment=False,
                                 statistics_dir=str(tmp / "statistics"), threads=1)
    p = pipeline.Pipeline(spec)
    n = p.statistics[NAME]["num_transitions"]
    return next(p.batches(0, n)), p.statistics[NAME]


def _sorted_samples(images, actions, obs_mask, action_mask, instructions):
    """Samples as a list of tuples, in an order fixed by their content (the two paths visit them differently)."""
    rows = [(np.asarray(images[i]), np.asarray(actions[i]), np.asarray(obs_mask[i]), np.asarray(action_mask[i]),
             instructions[i]) for i in range(len(actions))]
    return sorted(rows, key=lambda r: b"".join(x.tobytes() if isinstance(x, np.ndarray) else x for x in r))


def test_the_resident_windows_and_statistics_equal_the_rlds_pipelines(written, tmp_path):
    root, episodes = written
    raw, rlds_statistics = _rlds_epoch(root, tmp_path)
    arrays = resident.from_episodes(episodes, STD, S)
    statistics = resident.statistics(arrays, STD)
    assert arrays.num_steps == rlds_statistics["num_transitions"] == 2 + 5 + 7
    assert statistics["num_trajectories"] == rlds_statistics["num_trajectories"] == 3
    for group in ("action", "proprio"):
        for key in ("q01", "q99", "min", "max") + (("mask",) if group == "action" else ()):
            assert statistics[group][key] == rlds_statistics[group][key], (group, key)
        for key in ("mean", "std"):  # float64 sums in another episode order, then float32
            np.testing.assert_allclose(statistics[group][key], rlds_statistics[group][key], rtol=1e-6, atol=1e-9)

    normalizer = resident.window_normalizer(rlds_statistics, STD)
    w = jax.jit(resident.sample_windows, static_argnums=(2, 3))(arrays, jnp.arange(arrays.num_steps), M, K,
                                                              normalizer)
    mine = _sorted_samples(w.images, w.actions, w.observation_pad_mask, w.action_pad_mask,
                           [arrays.instructions[i].encode() for i in np.asarray(w.instruction)])
    theirs = _sorted_samples(raw["images"]["primary"], raw["actions"], raw["observation_pad_mask"],
                             raw["action_pad_mask"], list(raw["instruction"]))
    assert len(mine) == len(theirs)
    for a, b in zip(mine, theirs):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    padded = np.asarray(w.action_pad_mask).sum(1)
    assert padded.min() == 1 and np.asarray(w.observation_pad_mask).sum(1).min() == 1  # both ends are exercised


@pytest.mark.parametrize("suite", ["google_pick_coke_can", "libero_spatial"])
def test_the_other_layouts_standardise_as_their_written_datasets(suite, tmp_path):
    """The RT-1 (fractal) and LIBERO layouts: the statistics the RLDS reader computes beside the written dataset
    (writer.write_statistics) are those of the arrays, so every field reaches the standardisation as written."""
    import json

    from cronus_jax.data import rlds, writer

    layout, name = oxe.layout_for_suite(suite), oxe.generated_dataset_name(suite)
    episodes = [next(canonical_episodes(layout, 1, n, 16, seed=n)) for n in (3, 5)]
    path = writer.write_dataset(episodes, layout, tmp_path, name=name)
    written = json.loads((path / rlds.STATISTICS_FILE).read_text())
    mine = resident.statistics(resident.from_episodes(episodes, oxe.standardization(name), 16),
                               oxe.standardization(name))
    assert mine["num_transitions"] == written["num_transitions"] == 8
    for group in ("action", "proprio"):
        for key in ("q01", "q99", "min", "max"):
            assert mine[group][key] == written[group][key], (group, key)
    assert mine["action"]["mask"] == written["action"]["mask"]


def test_frames_of_another_size_are_resized_as_the_pipeline_resizes_them():
    from cronus_jax.data import pipeline

    frames = next(canonical_episodes("bridge", 1, 3, 40, seed=3))["images"]["image_0"]
    mine = resident.resize_frames(frames, S)
    theirs = np.round(pipeline.resize(frames, S).numpy() * 255).astype(np.uint8)
    assert mine.shape == (3, S, S, 3) and mine.dtype == np.uint8
    assert np.abs(mine.astype(int) - theirs).max() <= 1  # lanczos3 weights summed in another order
    assert resident.resize_frames(frames, 40) is frames


def _unit_images(seed, shape=(2, S, S, 3)):
    return np.random.default_rng(seed).uniform(0, 1, shape).astype(np.float32)


def test_the_crop_equals_tensorflows_crop_and_resize_for_the_same_box():
    import tensorflow as tf

    images = _unit_images(0, (2, 32, 30, 3))
    box = np.float32([0.03, 0.05, 0.03 + np.sqrt(0.9), 0.05 + np.sqrt(0.9)])
    mine = resident.crop_and_resize(jnp.asarray(images), jnp.asarray(box), S)
    theirs = tf.image.crop_and_resize(images, np.tile(box, (2, 1)), [0, 1], (S, S)).numpy()
    np.testing.assert_allclose(mine, theirs, atol=2e-6)
    drawn = np.stack([resident.crop_box(jax.random.PRNGKey(i)) for i in range(64)])
    np.testing.assert_allclose(drawn[:, 2:] - drawn[:, :2], np.sqrt(0.9), rtol=1e-6)  # scale 0.9, ratio 1
    assert drawn.min() >= 0 and drawn[:, 2:].max() <= 1 and drawn[:, :2].std() > 0.005


def test_brightness_and_contrast_equal_tensorflows():
    import tensorflow as tf

    images = _unit_images(1)
    np.testing.assert_allclose(resident.adjust_brightness(jnp.asarray(images), 0.13),
                               tf.image.adjust_brightness(images, 0.13).numpy(), atol=1e-6)
    np.testing.assert_allclose(resident.adjust_contrast(jnp.asarray(images), 1.17),
                               tf.image.adjust_contrast(images, 1.17).numpy(), atol=1e-6)


def test_saturation_and_hue_equal_opencvs_hsv_and_tensorflows():
    import cv2
    import tensorflow as tf

    from cronus_jax.data import pipeline

    images = _unit_images(2)
    images[0, :4] = images[0, :4, :, :1]  # grey pixels: no hue, no saturation
    hsv = np.asarray(resident.rgb_to_hsv(jnp.asarray(images)))
    cv = np.stack([cv2.cvtColor(i, cv2.COLOR_RGB2HSV) for i in images])
    np.testing.assert_allclose(hsv[..., 2], cv[..., 2], atol=1e-7)
    np.testing.assert_allclose(hsv[..., 1], cv[..., 1], atol=5e-6)  # OpenCV divides by V + FLT_EPSILON
    hue_gap = np.abs(hsv[..., 0] - cv[..., 0] / 360.0)
    assert np.minimum(hue_gap, 1 - hue_gap).max() < 1e-5
    np.testing.assert_allclose(resident.hsv_to_rgb(jnp.asarray(hsv)), images, atol=1e-6)
    for factor, delta in ((0.8, -0.05), (1.2, 0.05), (1.05, 0.01)):
        mine = np.clip(np.asarray(resident.adjust_saturation_and_hue(jnp.asarray(images), factor, delta)), 0, 1)
        np.testing.assert_allclose(mine, pipeline.saturation_and_hue(images, np.float32(factor), np.float32(delta)),
                                   atol=1e-5)
        tf_out = tf.image.adjust_hue(tf.image.adjust_saturation(images, factor), delta).numpy()
        np.testing.assert_allclose(mine, np.clip(tf_out, 0, 1), atol=1e-5)


def test_augmentation_is_one_draw_per_sample_within_the_releases_ranges():
    frames = next(canonical_episodes("bridge", 1, 2, S, seed=4))["images"]["image_0"]
    images = jnp.asarray(np.stack([frames[[0, 0, 1]], frames[[1, 1, 1]]]))  # padding frames repeat a frame
    out = np.asarray(jax.jit(resident.augment)(images, jax.random.PRNGKey(0)))
    assert out.shape == images.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 0], out[0, 1])  # the sample's frames share one draw
    np.testing.assert_array_equal(out[1, 0], out[1, 2])
    assert np.abs(out[0, 2].astype(int) - out[1, 2]).mean() > 1.0  # the same frame, other samples' draws
    assert np.abs(out[1, 2].astype(int) - np.asarray(images[1, 2])).mean() > 1.0
    # the brightness shift alone moves the mean by at most 0.2 (x 255); the other ops keep it close
    shift = np.abs(out.reshape(2, -1).mean(1) - np.asarray(images).reshape(2, -1).mean(1))
    assert shift.max() < 0.2 * 255 + 10


def _source(arrays, stage="post_train", **kwargs):
    from cronus_jax.data.windowing import PromptEncoder

    prompts = PromptEncoder(ByteTokenizer(), "bytes", 96)
    single = stage == "pretrain"
    tokenizer = None
    if single:
        from cronus_jax.model import cronus
        from cronus_jax.model.config import CronusConfig
        from cronus_jax.model.presets import model_preset

        tokenizer = cronus.action_tokenizer(CronusConfig.from_dict(model_preset("tiny")))
    return resident.ResidentSource(arrays, STD, NAME, prompts, stage, tokenizer, num_frames=1 if single else M,
                                   chunk_length=1 if single else K, **kwargs)


def test_batches_are_a_pure_function_of_seed_and_step(written):
    from cronus_jax.model import cronus

    arrays = resident.from_episodes(written[1], STD, S)
    source = _source(arrays, seed=3)
    first, again, fresh = source.batch(5, 4), source.batch(5, 4), _source(arrays, seed=3).batch(5, 4)
    assert isinstance(first, cronus.PostTrainBatch)
    assert first.images.shape == (4, M, S, S, 3) and first.images.dtype == jnp.uint8
    assert first.actions.shape == (4, K, 7) and first.token_ids.shape == (4, 96)
    for x, y, z in zip(first, again, fresh):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    other = source.batch(6, 4)
    assert not np.array_equal(first.images, other.images)
    halves = [_source(arrays, seed=3, process_index=i, process_count=2).batch(5, 2) for i in range(2)]
    for whole, *parts in zip(first, *halves):  # two processes split the same global batch
        np.testing.assert_array_equal(whole, np.concatenate(parts))
    plain = _source(arrays, seed=3, augment=False).batch(5, 4)
    np.testing.assert_array_equal(plain.actions, first.actions)
    assert not np.array_equal(plain.images, first.images)
    stage1 = _source(arrays, "pretrain", seed=3).batch(0, 4)
    assert isinstance(stage1, cronus.PretrainBatch) and stage1.images.shape == (4, S, S, 3)
    assert stage1.target_mask.sum(1).tolist() == [7] * 4
    assets = source.assets
    assert assets["statistics"]["dataset"] == NAME and set(assets["statistics"]["datasets"]) == {NAME}
    assert assets["statistics"]["action"] == resident.statistics(arrays, STD)["action"]
    assert assets["tokenizer"] == {"kind": "bytes"} and assets["prompt_format"] == "bytes"


def test_saved_arrays_load_back_and_a_bad_file_is_one_sentence_naming_it(written, tmp_path):
    arrays = resident.from_episodes(written[1], STD, S)
    path = resident.save_arrays(tmp_path / "demos.npz", arrays)
    back = resident.load_arrays(path)
    assert back.instructions == arrays.instructions
    for x, y in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(arrays)):
        np.testing.assert_array_equal(x, y)
    assert not list(tmp_path.glob("*.tmp"))

    def message(file):
        with pytest.raises(DatasetError) as info:
            resident.load_arrays(file)
        text = str(info.value)
        assert str(file) in text and "\n" not in text
        return text

    assert "does not exist" in message(tmp_path / "missing.npz")
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    assert "cannot be read" in message(tmp_path / "garbage.npz")
    leaves = {k: np.asarray(getattr(arrays, k)) for k in resident.ARRAY_KEYS[:-1]}
    np.savez(tmp_path / "no_actions.npz", **{k: v for k, v in leaves.items() if k != "actions"},
             instructions=np.asarray(arrays.instructions))
    assert "lacks ['actions']" in message(tmp_path / "no_actions.npz")
    np.savez(tmp_path / "short.npz", **dict(leaves, actions=leaves["actions"][:-1]),
             instructions=np.asarray(arrays.instructions))
    assert "actions has shape" in message(tmp_path / "short.npz")


def _fake_rollout(calls):
    def expert_episodes(suite, episodes, seed, image_size, batch_size=16, tasks=None, max_steps=None,
                        trials="evaluation", diverse=False):
        calls.append((suite, episodes, seed, image_size, tasks, max_steps, trials, diverse))
        for episode in canonical_episodes("bridge", episodes, 5, image_size, seed):
            yield dict(episode, images={"3rd_view": episode["images"]["image_0"]}, trial_id=0, success=True)

    return types.SimpleNamespace(expert_episodes=expert_episodes, default_batch_size=lambda elsewhere: 1)


def test_sim_reader_arrays_generates_once_then_reads_the_cache(tmp_path, monkeypatch):
    from cronus_jax.data import demos, generate
    from cronus_jax.train import loop
    from cronus_jax.train.config import base_config

    calls = []
    monkeypatch.setitem(sys.modules, generate.ROLLOUT_MODULE, _fake_rollout(calls))
    config = base_config("post_train", "tiny")
    config.data.update(source="sim", sim_reader="arrays", dir=str(tmp_path), episodes=2, sim_image_size=32,
                       sim_tasks="carrot_on_plate", sim_max_steps=30, batch_size=2)
    config.model.siglip.image_size = config.model.dino.image_size = S
    p = loop.plan(config)
    source = make_source(config.data, p.stage, p.model_config)
    assert isinstance(source, resident.ResidentSource)
    assert calls == [("widowx_bridge", 2, 0, 32, ("carrot_on_plate",), 30, "evaluation", False)]
    key = demos.cache_key("widowx_bridge", ("carrot_on_plate",), 2, 32, 0, 30)
    assert [f.name for f in tmp_path.iterdir()] == [f"{key}.bridge-r1-{S}px.npz"]
    batch = source.batch(0, 2)
    loop.check_batch(batch, p, 0)
    assert batch.images.shape == (2, p.model_config.num_frames, S, S, 3)
    again = make_source(config.data, p.stage, p.model_config)
    assert len(calls) == 1  # read from the cache
    for x, y in zip(batch, again.batch(0, 2)):
        np.testing.assert_array_equal(x, y)
    config.data.update(sim_trials="demonstration", sim_diverse=True)  # another set, under another name
    make_source(config.data, p.stage, p.model_config)
    assert calls[-1][-2:] == ("demonstration", True) and len(calls) == 2
    assert (tmp_path / f"{key}-demonstration-diverse.bridge-r1-{S}px.npz").is_file()
    config.data.sim_trials = "all"
    with pytest.raises(ConfigError, match="data.sim_trials='all'; expected one of evaluation, demonstration"):
        make_source(config.data, p.stage, p.model_config)
    config.data.sim_reader = "tfdata"
    with pytest.raises(ConfigError, match=r"data.sim_reader='tfdata'; expected one of \('auto', 'rlds', 'arrays'\)"):
        make_source(config.data, p.stage, p.model_config)
    assert resident.resolve_sim_reader("auto") == "rlds"  # TensorFlow imports on this machine
    monkeypatch.setattr(resident, "tensorflow_imports", lambda: False)
    assert resident.resolve_sim_reader("auto") == "arrays"


def test_the_resident_path_needs_no_tensorflow():
    code = "import sys, cronus_jax.data.resident; print('tensorflow' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"
