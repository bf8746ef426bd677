"""Every numeric config field outside its domain (NaN and Inf included) is refused before anything is compiled, in
one sentence that names the field's dotted path, the value and the domain; train.py exits with that sentence and
writes nothing to its work dir."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from cronus_jax.model.config import ConfigError, CronusConfig
from cronus_jax.model.presets import model_preset
from cronus_jax.train.loop import plan

ROOT = Path(__file__).resolve().parents[1]
NAN, INF = float("nan"), float("inf")
NUMBER_ABOVE_0 = "> 0 (a finite number)"
UNIT_INTERVAL_OPEN = "in [0, 1) (a finite number)"
INTEGER_FROM_1 = ">= 1 (an integer)"
INTEGER_FROM_0 = ">= 0 (an integer)"


def _config():
    import importlib.util

    spec = importlib.util.spec_from_file_location("post_train", ROOT / "configs" / "post_train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config("tiny")


def _set(config, path, value):
    *sections, key = path.split(".")
    for section in sections:
        config = config[section]
    config[key] = value


OUT_OF_DOMAIN = [  # (dotted path, a value outside the domain, the domain in words)
    ("optim.lr", -1.0, NUMBER_ABOVE_0), ("optim.lr", 0.0, NUMBER_ABOVE_0), ("optim.lr", NAN, NUMBER_ABOVE_0),
    ("optim.lr", INF, NUMBER_ABOVE_0),
    ("optim.b1", 1.0, UNIT_INTERVAL_OPEN), ("optim.b2", -0.1, UNIT_INTERVAL_OPEN),
    ("optim.b2", NAN, UNIT_INTERVAL_OPEN),
    ("optim.eps", 0.0, NUMBER_ABOVE_0), ("optim.clip", 0.0, NUMBER_ABOVE_0), ("optim.clip", NAN, NUMBER_ABOVE_0),
    ("optim.clip", INF, NUMBER_ABOVE_0), ("optim.weight_decay", -0.01, ">= 0 (a finite number)"),
    ("optim.warmup_steps", -1, INTEGER_FROM_0), ("optim.grad_accum", 0, INTEGER_FROM_1),
    ("optim.ema_decay", 1.0, "in [0, 1) (a finite number, or None: no EMA of the parameters)"),
    ("data.episodes", 0, INTEGER_FROM_1), ("data.episode_length", 0, INTEGER_FROM_1),
    ("data.sim_image_size", 8, ">= 16 (an integer)"), ("data.sim_max_steps", -1, INTEGER_FROM_0),
    ("data.prompt_length", 0, INTEGER_FROM_1), ("data.seed", -1, INTEGER_FROM_0),
    ("data.shuffle_buffer", -1, INTEGER_FROM_0), ("data.threads", 0, INTEGER_FROM_1),
    ("data.ram_budget_gb", 0.0, NUMBER_ABOVE_0), ("data.ram_budget_gb", INF, NUMBER_ABOVE_0),
    ("data.prefetch", 0, INTEGER_FROM_1),
    ("train.steps", 0, INTEGER_FROM_1), ("train.log_every", 0, INTEGER_FROM_1),
    ("train.checkpoint_every", 0, INTEGER_FROM_1), ("train.keep_last", 0, INTEGER_FROM_1),
    ("train.keep_every", 0, ">= 1 (an integer, or None: only the last train.keep_last are kept)"),
    ("seed", -1, INTEGER_FROM_0),
    ("model.num_past_frames", -1, INTEGER_FROM_0), ("model.action_bins", 0, INTEGER_FROM_1),
    ("model.decoder.chunk_length", 0, INTEGER_FROM_1), ("model.decoder.action_dim", 0, INTEGER_FROM_1),
    ("model.decoder.mlp_ratio", NAN, NUMBER_ABOVE_0), ("model.decoder.norm_eps", 0.0, NUMBER_ABOVE_0),
    ("model.decoder.num_div_chunks", 0, ">= 1 (an integer, or None: one chunk per past frame)"),
    ("model.diffusion.guidance_scale", -1.0, ">= 0 (a finite number)"),
    ("model.diffusion.guidance_scale", INF, ">= 0 (a finite number)"),
    ("model.diffusion.sample_steps", 0, INTEGER_FROM_1), ("model.diffusion.train_steps", 0, INTEGER_FROM_1),
    ("model.diffusion.repeated_steps", 0, INTEGER_FROM_1), ("model.diffusion.cfg_dropout", 1.0, UNIT_INTERVAL_OPEN),
    ("model.diffusion.ddim_eta", 1.5, "in [0, 1] (a finite number)"),
    ("model.siglip.image_size", 0, INTEGER_FROM_1), ("model.siglip.norm_eps", -1e-6, NUMBER_ABOVE_0),
    ("model.dino.layer_scale", 0.0, "> 0 (a finite number, or None: no LayerScale)"),
    ("model.dino.num_registers", -1, INTEGER_FROM_0),
    ("model.dino.pixel_std", (0.5, 0.0, 0.5), "3 finite numbers, each > 0"),
    ("model.dino.pixel_mean", (0.5, NAN, 0.5), "3 finite numbers"),
    ("model.llm.rope_theta", 0.0, NUMBER_ABOVE_0), ("model.llm.norm_eps", NAN, NUMBER_ABOVE_0),
]


@pytest.mark.parametrize("path, value, domain", OUT_OF_DOMAIN, ids=[f"{p}={v!r}" for p, v, _ in OUT_OF_DOMAIN])
def test_a_value_outside_its_domain_is_one_sentence_naming_the_field(path, value, domain):
    config = _config()
    _set(config, path, value)
    with pytest.raises(ConfigError) as info:
        plan(config)
    assert str(info.value) == f"{path}={value!r} must be {domain}."


@pytest.mark.parametrize("path, value", [("num_past_frames", 1.5), ("decoder.depth", True), ("llm.width", "64"),
                                         ("dino.pixel_std", (0.5, 0.5))])
def test_a_model_field_of_the_wrong_kind_is_refused(path, value):
    """The model's settings arrive as plain dicts (no ml_collections types): a float, a bool or a string where an
    integer goes, or a short tuple, is named like a value out of range."""
    d = model_preset("tiny")
    *sections, key = path.split(".")
    (d[sections[0]] if sections else d)[key] = value
    with pytest.raises(ConfigError) as info:
        CronusConfig.from_dict(d)
    assert str(info.value).startswith(f"model.{path}={value!r} must be ")


def test_settings_that_depend_on_each_other_are_named_together():
    config = _config()
    config.optim.warmup_steps = config.train.steps
    with pytest.raises(ConfigError, match=r"^optim.warmup_steps=300 must be < train.steps=300, or the learning rate"):
        plan(config)
    config = _config()
    config.data.batch_size = 3
    with pytest.raises(ConfigError, match=r"^data.batch_size=3 must be a positive multiple of the 2 devices\.$"):
        plan(config, devices=jax.devices()[:1] * 2)  # the plan reads only how many devices there are


@pytest.mark.parametrize("entry", ["backbone=inf", "backbone=nan", "backbone=-0.5"])
def test_a_learning_rate_scale_outside_its_domain_is_named(entry):
    config = _config()
    config.optim.lr_scales = entry
    with pytest.raises(ConfigError, match=rf"^optim.lr_scales entry '{entry}'; expected 'pattern=scale' with a scale "
                                          r">= 0 \(a finite number\)"):
        plan(config)


@pytest.mark.parametrize("mixture", ["bridge_dataset:inf", "bridge_dataset:nan", "bridge_dataset:0",
                                     "bridge_dataset:-1"])
def test_a_mixture_weight_outside_its_domain_is_named(mixture, tmp_path):
    from cronus_jax.data import DatasetError
    from cronus_jax.data.pipeline import PipelineSpec, parse_mixture

    spec = PipelineSpec(data_dir=str(tmp_path), mixture=parse_mixture(mixture))
    weight = mixture.split(":")[1]
    with pytest.raises(DatasetError, match=rf"^data.datasets gives 'bridge_dataset' the weight {float(weight)}; "
                                           r"expected a weight > 0 \(a finite number\)\.$"):
        spec.validate()


def test_train_cli_refuses_a_negative_learning_rate_and_writes_nothing(tmp_path):
    workdir = tmp_path / "run"
    out = subprocess.run([sys.executable, "train.py", "--config", "configs/post_train.py:tiny", "--workdir",
                          str(workdir), "--config.optim.lr=-1"], cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"},
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.strip().splitlines()[-1] == "error: optim.lr=-1.0 must be > 0 (a finite number)."
    assert "Traceback" not in out.stderr and not workdir.exists()
