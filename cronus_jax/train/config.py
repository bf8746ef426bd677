"""The training config every `configs/*.py` file starts from (ml_collections; any field can be overridden
on the command line, e.g. `--config.optim.lr=2e-5`). Defaults are the official release's
(https://github.com/InternRobotics/CronusVLA; the CronusVLA paper, appendix "Training Details")."""

from __future__ import annotations

from typing import Any

import ml_collections

from cronus_jax.model.config import NON_NEGATIVE_INT, POSITIVE, POSITIVE_INT, Domain, check_fields
from cronus_jax.model.presets import model_preset

# Per variant: (global batch, steps) of the release, and what the tiny CPU run uses instead.
RELEASE_SCHEDULE = {"tiny": (8, 300), "small": (128, 4_000), "qwen05b": (1024, 40_000), "llama7b": (512, 50_000)}
TRAINED_FROM_SCRATCH = ("tiny", "small")  # no published weights: trained here from simulator demonstrations

# The domain of every numeric field outside `model` (CronusConfig.validate) and `optim` (optim.check_optim), by
# section ("" = the top level). data.batch_size is the plan's: a positive multiple of the devices.
FIELD_DOMAINS = {
    "": {"seed": NON_NEGATIVE_INT},
    "data": {"episodes": POSITIVE_INT, "episode_length": POSITIVE_INT,
             "sim_image_size": Domain(integer=True, low=16),  # the renderer's smallest frame
             "sim_max_steps": NON_NEGATIVE_INT,  # 0: each task's own length
             "prompt_length": POSITIVE_INT, "seed": NON_NEGATIVE_INT,
             "shuffle_buffer": NON_NEGATIVE_INT,  # 0 or 1: no shuffling
             "threads": POSITIVE_INT, "ram_budget_gb": POSITIVE, "prefetch": POSITIVE_INT},
    "train": {"steps": POSITIVE_INT, "log_every": POSITIVE_INT, "checkpoint_every": POSITIVE_INT,
              "keep_last": POSITIVE_INT, "split_projection_rows": NON_NEGATIVE_INT,
              "keep_every": Domain(integer=True, low=1, none_means="only the last train.keep_last are kept")},
}


def check_domains(config: Any) -> None:
    """Raise a one-sentence ConfigError naming the first field of FIELD_DOMAINS whose value is outside its
    domain (NaN and Inf never are inside one)."""
    for section, domains in FIELD_DOMAINS.items():
        check_fields(section, config[section] if section else config, domains)


def base_config(stage: str, variant: str) -> ml_collections.ConfigDict:
    batch, steps = RELEASE_SCHEDULE.get(variant, (8, 300))
    c = ml_collections.ConfigDict()
    c.variant = variant
    c.stage = stage
    c.seed = 0
    c.model = model_preset(variant)

    c.data = ml_collections.ConfigDict()
    # "sim": MJX expert demonstrations generated once and cached (the embedded default of `tiny`);
    # "synthetic": procedural arrays, no simulator; "rlds": datasets on local disk; "lerobot": the LeRobot dataset
    # in data.dir (or data.datasets' entries, as for rlds)
    c.data.source = "sim" if variant in TRAINED_FROM_SCRATCH else "synthetic"
    c.data.batch_size = batch
    c.data.episodes = 12 if variant == "tiny" else 32  # synthetic and sim: how many episodes
    c.data.episode_length = 16  # synthetic only
    c.data.sim_suite = "widowx_bridge"
    c.data.sim_tasks = "spoon_on_towel,carrot_on_plate,stack_cube"  # the 60-step tasks: quick to generate
    c.data.sim_image_size = 224
    c.data.sim_max_steps = 40  # the experts finish in ~20 steps; simulating the full 60 costs 50% more
    # "evaluation": the suite's own trials (what eval.py measures on); "demonstration": layouts drawn apart from them
    c.data.sim_trials = "evaluation"
    c.data.sim_diverse = False  # demonstrator styles: speed, hover, hand noise, pushes recovered from (clean commands)
    # how data.source="sim" is read: "rlds" (written as RLDS, read through tf.data), "arrays" (kept as arrays and
    # batched on the accelerator, cronus_jax/data/resident.py: no TensorFlow needed), "auto" (rlds when TF imports)
    c.data.sim_reader = "auto"
    c.data.prompt_length = 96  # byte-level prompts of the synthetic source are ~80 tokens
    c.data.seed = 0
    # data.source="rlds": a mixture of RLDS datasets on local disk (cronus_jax/data/pipeline.py)
    c.data.dir = ""  # holds <name>/<version>/ for every dataset of the mixture (sim: the cache, "" = default)
    c.data.datasets = ""  # the mixture, "name:weight,...", e.g. "bridge_dataset:1.0,fractal20220817_data:1.0"
    # (a LeRobot dataset is "lerobot:<dir>:weight", <dir> absolute or under data.dir)
    c.data.declarations = ""  # YAML/JSON files declaring datasets outside the registry, comma-separated (docs/data.md)
    c.data.weighting = "transitions"  # weight x each dataset's transitions (the release), or "explicit"
    c.data.split = "train"
    c.data.shuffle_buffer = 250_000  # elements (windowed steps), the release's
    c.data.augment = True
    c.data.threads = 8  # tf.data's private thread pool and autotune CPU budget
    c.data.ram_budget_gb = 16.0  # tf.data autotune buffer budget
    c.data.prefetch = 4  # batches made ahead of the training loop
    c.data.skip_unlabeled = True
    c.data.statistics_dir = ""  # cache of computed statistics; "" = ~/.cache/cronus_jax/statistics
    c.data.tokenizer = "bytes"  # or a tokenizer.json / tokenizer.model path
    c.data.prompt_format = ""  # "" = "bytes" for the byte tokenizer, else the LLM family's (llama2, qwen2)

    c.optim = ml_collections.ConfigDict()
    c.optim.lr = 4e-5
    c.optim.schedule = "constant"
    c.optim.warmup_steps = 0
    c.optim.clip = 1.0
    c.optim.weight_decay = 0.0
    c.optim.b1, c.optim.b2, c.optim.eps = 0.9, 0.999, 1e-8
    c.optim.grad_accum = 1
    c.optim.freeze = ()  # regexes over 'params/backbone/vision/...'
    # 'pattern=scale,...': the lr of the parameters whose path matches, times scale (first match), e.g. 'backbone=0.1'
    c.optim.lr_scales = ""
    c.optim.ema_decay = ml_collections.config_dict.placeholder(float)

    c.train = ml_collections.ConfigDict()
    c.train.steps = steps
    c.train.precision = "bfloat16"
    c.train.remat = False
    # With remat: what each layer keeps for the backward pass (cronus_jax.model.layers.REMAT_POLICIES).
    c.train.remat_policy = "nothing_saveable"
    # Each layer stack as one lax.scan: the same parameters and results, one layer per stack in the program.
    c.train.scan_layers = False
    # The backbone's attention: "auto" (cuDNN's fused kernel on an NVIDIA GPU in bf16, else XLA's), "xla" or "cudnn".
    c.train.attention = "auto"
    # From this many rows on, a self-attention's q, k and v as one matmul each (layers.Implementation); 0: never.
    c.train.split_projection_rows = 0
    c.train.log_every = 10
    c.train.checkpoint_every = 1000
    c.train.keep_last = 3
    c.train.keep_every = ml_collections.config_dict.placeholder(int)
    c.train.mesh = ml_collections.ConfigDict({"data": -1, "fsdp": 1})

    c.init = ml_collections.ConfigDict()
    c.init.checkpoint = ""  # a training workdir or a converted-weights directory
    c.init.parts = ("backbone", "modulator", "dit", "uncondition")

    if variant == "tiny":  # seconds per step on 2 CPU cores; a clearly falling loss in minutes
        c.optim.lr = 1e-3
        c.train.precision = "float32"
        c.train.checkpoint_every = 100
        c.data.shuffle_buffer, c.data.threads, c.data.ram_budget_gb = 2_000, 2, 2.0  # a 2-core CPU machine
    if variant == "small":  # one GPU: bf16, a warmed-up cosine schedule from a from-scratch learning rate
        c.optim.lr, c.optim.schedule, c.optim.warmup_steps = 3e-4, "cosine", 200
        c.data.episodes = 1_000
    return c
