"""Configs, parameter counts against the paper, and the command-line entry points."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cronus_jax.model.config import ConfigError, CronusConfig
from cronus_jax.model.cronus import CronusVLA, abstract_params
from cronus_jax.model.presets import model_preset
from cronus_jax.tools.params import count_by_part

ROOT = Path(__file__).resolve().parents[1]

PAPER_M = {  # the paper's "Model Details" table, millions of parameters
    "qwen05b": {"vision": 731, "projector": 28, "llm": 630},
    "llama7b": {"vision": 731, "projector": 71, "llm": 6738, "decoder": 135},
}


def _counts(variant):
    return count_by_part(abstract_params(CronusVLA(CronusConfig.from_dict(model_preset(variant)))))


@pytest.mark.parametrize("variant", ["qwen05b", "llama7b"])
def test_parameter_counts_match_the_paper(variant):
    counts = _counts(variant)
    for part, millions in PAPER_M[variant].items():
        assert abs(counts[part] / 1e6 - millions) / millions < 0.03, (variant, part, counts[part])
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")


def test_qwen05b_decoder_count_is_dit_b_plus_an_896_wide_modulator():
    """Pinned: README explains why this differs from the paper's single 135M figure."""
    assert _counts("qwen05b")["decoder"] == 115_795_077


def test_unknown_variant_names_the_known_ones():
    with pytest.raises(ConfigError, match=r"unknown config variant 'huge'; expected one of tiny, small, qwen05b, llama7b"):
        model_preset("huge")


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["llm"].update(heads=3), r"model.llm.width=64 must be divisible by model.llm.heads=3"),
    (lambda d: d["llm"].update(kv_heads=3), r"model.llm.heads=4 must be a multiple of model.llm.kv_heads=3"),
    (lambda d: d["llm"].update(colour="red"), r"model.llm has unknown keys \['colour'\]"),
    (lambda d: d.update(projector="conv"), r"model.projector='conv'; expected one of"),
    (lambda d: d["decoder"].update(size="XL"), r"model.decoder.size='XL'; expected one of \['B', 'L', 'S'\]"),
    (lambda d: d["dino"].update(image_size=252), r"model.siglip and model.dino must produce the same number"),
    (lambda d: d["dino"].update(image_size=256), r"model.dino.image_size=256 must be a multiple of model.dino.patch_size=14"),
    (lambda d: d["diffusion"].update(sample_steps=200), r"model.diffusion.sample_steps=200 exceeds"),
    (lambda d: d.update(num_past_frames=-1), r"model.num_past_frames=-1 must be >= 0"),
    (lambda d: d.pop("llm"), r"model.llm is missing"),
])
def test_bad_config_values_are_reported_in_one_sentence(edit, message):
    d = model_preset("tiny")
    edit(d)
    with pytest.raises(ConfigError, match=message):
        CronusConfig.from_dict(d)


def test_decoder_size_picks_dit_defaults_and_explicit_fields_win():
    d = model_preset("qwen05b")
    d["decoder"] = {"size": "L"}
    c = CronusConfig.from_dict(d)
    assert (c.decoder.width, c.decoder.depth, c.decoder.heads) == (1024, 24, 16)
    d["decoder"] = {"size": "S", "depth": 4}
    c = CronusConfig.from_dict(d)
    assert (c.decoder.width, c.decoder.depth, c.decoder.heads) == (384, 4, 4)
    assert CronusConfig.from_dict(c.to_dict()) == c


def _run(*args, timeout=600):
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_params_tool_prints_one_json_object():
    out = _run("-m", "cronus_jax.tools.params", "--config", "configs/post_train.py:tiny")
    assert out.returncode == 0, out.stderr
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(counts) == {"vision", "projector", "llm", "decoder", "total"}
    assert counts == _counts("tiny")


def test_params_tool_reports_a_bad_override_in_one_line():
    out = _run("-m", "cronus_jax.tools.params", "--config", "configs/post_train.py:tiny",
               "--config.model.llm.heads=3")
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1] == "error: model.llm.width=64 must be divisible by model.llm.heads=3."


@pytest.mark.parametrize("args, message", [
    (["train.py", "--config", "configs/nope.py:tiny", "--workdir", "unused"],
     "error: --config=configs/nope.py:tiny: [Errno 2] No such file or directory: 'configs/nope.py'; expected a "
     "config file and variant such as configs/post_train.py:tiny."),
    (["-m", "cronus_jax.tools.params", "--config", "configs/post_train.py:huge"],
     "error: --config=configs/post_train.py:huge: unknown config variant 'huge'; expected one of tiny, small, qwen05b, "
     "llama7b."),
    (["-m", "cronus_jax.tools.params", "--config", "configs/post_train.py:tiny", "--config.train.stepz=3"],
     "error: --config.train.stepz: the config has no field 'stepz'; did you mean 'steps'?"),
    (["-m", "cronus_jax.tools.params", "--config", "configs/post_train.py:tiny", "--config.train.steps=abc"],
     "error: --config.train.steps=abc: invalid literal for int() with base 10: 'abc'"),
    (["train.py", "--config", "configs/post_train.py:tiny", "--workdir", "--workdir", "runs/x"],
     "error: unexpected argument 'runs/x'; every option is a --flag, its value after it or after '='."),
    (["train.py", "--config", "configs/post_train.py:tiny", "--workdir", "--noprogress"],
     "error: --workdir='--noprogress' is a flag, not a value; expected a value after --workdir."),
])
def test_config_file_and_override_mistakes_are_one_line(args, message):
    """ml_collections would print its loader's traceback, or defer a missing file's error to the first use."""
    out = _run(*args)
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.strip().splitlines()[-1] == message and "Traceback" not in out.stderr


@pytest.mark.parametrize("args, message", [
    (["--policy", "oracle"], "--policy='oracle'; expected one of"),
    (["--suite", "kitchen"], "--suite='kitchen'; expected one of"),
    (["--trials_per_task", "-1"], "--trials_per_task=-1 must be >= 0"),
])
def test_eval_reports_bad_flags_in_one_line(args, message):
    out = _run("eval.py", *args)
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr


def test_eval_default_batch_size_is_one_trial_on_cpu():
    out = _run("-c", "import eval; eval.FLAGS(['eval.py']); print(eval.batch_size())", timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "1"


def test_forward_tool_runs_the_whole_model_end_to_end():
    """The tiny model once on generated frames: both losses, a gradient and three policy steps."""
    out = _run("-m", "cronus_jax.tools.forward", "--config", "configs/post_train.py:tiny")
    assert out.returncode == 0, out.stderr[-3000:]
    lines = dict(line.split(": ", 1) for line in out.stdout.strip().splitlines() if ": " in line)
    stage2 = json.loads(lines["stage2"])
    assert stage2["images"] == [1, 4, 224, 224, 3]
    assert stage2["grad_norm"] > 0
    steps = json.loads(lines["policy_steps"])
    assert [s["fifo_count"] for s in steps] == [1, 2, 3]
    assert all(s["action_chunk"] == [1, 16, 7] for s in steps)


def test_runtime_imports_no_torch_transformers_or_timm():
    code = ("import sys, cronus_jax.weights.convert, cronus_jax.inference.policy, cronus_jax.inference.server, cronus_jax.train.loop; "
            "print(sorted(m for m in ('torch', 'transformers', 'timm', 'diffusers') if m in sys.modules))")
    out = _run("-c", code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


COMPILE_SOMETHING = """
from cronus_jax.cli import enable_compilation_cache
print(enable_compilation_cache(min_compile_time_s=0))
import jax, jax.numpy as jnp
jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((64, 64))).block_until_ready()
"""


@pytest.mark.parametrize("setting", ["dir", "off"])
def test_commands_keep_compiled_programs_in_the_cache_directory(tmp_path, setting):
    """`enable_compilation_cache`, which cli.run calls for train.py and eval.py, stores compiled programs in
    $CRONUS_JAX_CACHE, so a rerun skips XLA; CRONUS_JAX_CACHE=off stores nothing."""
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(CRONUS_JAX_CACHE=str(cache) if setting == "dir" else "off", JAX_PLATFORMS="cpu", HOME=str(tmp_path))
    done = subprocess.run([sys.executable, "-c", COMPILE_SOMETHING], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    if setting == "dir":
        assert done.stdout.split()[0] == str(cache)
        assert any(cache.iterdir()), "no compiled program was written"
    else:
        assert done.stdout.split()[0] == "None"
        assert not cache.exists() and not (tmp_path / ".cache").exists()
