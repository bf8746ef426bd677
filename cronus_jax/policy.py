"""The policy a robot (or a simulator, or the server) calls: load a bundle, `reset()`, `step(image,
instruction) -> action`.

One compiled step per batch size: resize to the model's resolution (and an optional centre crop), one
backbone pass on the current frame, the FIFO of past features, DDIM with guidance, the adaptive ensemble
over recent chunks or chunked execution, and unnormalisation with the bundle's dataset statistics
(identity where the bundle has none). The history resets on `reset()` and whenever the instruction
changes. `Policy.episode_step` is that step on an explicit `Episode` (the history as a value), so that one
policy steps many histories: the server's clients. The evaluation loop (`evaluation.policy_loop`) runs the same
pure step (`act_step`).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax import actions as act
from cronus_jax import text
from cronus_jax.model import cronus
from cronus_jax.model.config import DIT_KERNELS, ConfigError, CronusConfig
from cronus_jax.model.layers import ATTENTION_CHOICES, resolve_attention
from cronus_jax.weights import store

PROMPT_BUCKET = 32  # prompts are padded to a multiple of this, so few programs are compiled
EXECUTIONS = ("ensemble", "chunk")
GEMMS = ("xla", "cublaslt")
GRAPHS = ("serial", "concurrent")
DOTS = ("separate", "merged")


def gpu_compiler_options(gemms: str = "xla", graphs: str = "serial", dots: str = "separate") -> dict[str, Any]:
    """XLA options for how a step compiles on NVIDIA GPUs (other backends ignore them).
    `gemms`: the matmuls as "xla", its default (mostly Triton GEMMs, cuBLAS where autotuning picks it), or
    "cublaslt": every matmul a cuBLASLt call that takes its bias, GELU or residual add as epilogue. Compiled for
    an NVIDIA GPU, "cublaslt" makes a DiT block with the Pallas attention 11 kernels instead of 15, where XLA's
    Triton GEMMs split the small matmuls' contraction and add the epilogues as kernels of their own.
    `graphs`: how the kernels XLA captures as CUDA graphs are ordered. "serial", its default, makes each wait for
    the one before; "concurrent" orders them only by the buffers they share, so independent work (DINOv2's and
    SigLIP's layers) can run at once on a card that one small kernel leaves mostly idle. Buffer assignment then
    reuses fewer temporaries, so the step's scratch memory grows.
    `dots`: "separate" keeps matmuls that share an input apart; "merged" is XLA's default, whose dot merger joins
    them (the LLM's q, k and v projections; qwen05b's gate and up) by concatenating their weights. The weights
    are the step's arguments, so that concatenation copies them on every call: 3.0 GiB a llama7b step, read and
    written again, beside the 14 GiB it reads once (bench/gpu_compile.py)."""
    if gemms not in GEMMS:
        raise ConfigError(f"gemms={gemms!r}; expected one of {', '.join(GEMMS)}.")
    if graphs not in GRAPHS:
        raise ConfigError(f"graphs={graphs!r}; expected one of {', '.join(GRAPHS)}.")
    if dots not in DOTS:
        raise ConfigError(f"dots={dots!r}; expected one of {', '.join(DOTS)}.")
    options = {"xla_gpu_enable_triton_gemm": False, "xla_gpu_enable_cublaslt": True} if gemms == "cublaslt" else {}
    if graphs == "concurrent":
        options["xla_gpu_command_buffer_scheduling_mode"] = "CONCURRENT"
    if dots == "separate":
        options["xla_gpu_dot_merger_threshold_mb"] = 0
    return options


@functools.cache
def constants_are_hoisted() -> bool:
    """Whether this process's JAX hands an array that a jitted function closes over to the program as an argument
    prepared once, rather than embedding its values in the program, so that a step may close over its weights.
    It does where JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=1 was set when JAX was imported (JAX reads it then; JAX's
    announced default, docs.jax.dev internals/constants); `python -m cronus_jax.serve` and the benches set it."""
    probe = jnp.arange(16, dtype=jnp.float32)
    return "jax.const" in jax.jit(lambda x: x + probe).lower(jnp.float32(0)).as_text()


def check_cudnn_here(flag: str, value: str, instead: str) -> None:
    """`flag=value` where "cudnn" is named on a process without a GPU: a clear error, where compiling would fail
    with a lowering error that names neither."""
    if value == "cudnn" and jax.default_backend() != "gpu":
        raise ConfigError(f"{flag}='cudnn' needs an NVIDIA GPU (cuDNN); this process runs on "
                          f"{jax.default_backend()}, so use {instead}.")


def policy_attention(attention: str, dtype: Any, head_dims: Sequence[int]) -> str:
    """The implementation a policy's backbone attention (one of ATTENTION_CHOICES) runs as on this process's
    default device. cuDNN's, named, only where that is a GPU (`check_cudnn_here`)."""
    if attention not in ATTENTION_CHOICES:
        raise ConfigError(f"attention={attention!r}; expected one of {', '.join(ATTENTION_CHOICES)}.")
    check_cudnn_here("attention", attention, "attention='xla' or 'auto'")
    return resolve_attention(attention, jax.devices()[0], dtype, head_dims)


@functools.partial(jax.jit, static_argnums=1)  # one compiled program per frame shape, not op-by-op dispatch
def resize_frames(images: jax.Array, size: int) -> jax.Array:
    """(B, H, W, 3) uint8 -> (B, size, size, 3) uint8 by the training pipeline's resize (lanczos3 with
    antialiasing, rounded; `data.pipeline.resize` in TensorFlow), so a policy sees camera frames resampled
    as its training frames were. Identity when already at size (eval renders at the model's resolution)."""
    if images.shape[1:3] == (size, size):
        return images
    out = jax.image.resize(images.astype(jnp.float32), (images.shape[0], size, size, 3), "lanczos3", antialias=True)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def action_bounds(statistics: dict | None, action_dim: int) -> tuple[jax.Array, jax.Array, jax.Array] | None:
    """(q01, q99, mask) of a bundle's action statistics, or None where it has none (identity)."""
    stats = (statistics or {}).get("action")
    if not stats:
        return None
    mask = stats.get("mask", [True] * (action_dim - 1) + [False])
    return (jnp.asarray(stats["q01"], jnp.float32), jnp.asarray(stats["q99"], jnp.float32), jnp.asarray(mask, bool))


UNNAMED_DATASET = "default"  # the key of statistics stored without a dataset name


def dataset_statistics(statistics: dict | None) -> dict[str, dict]:
    """Every dataset's statistics a checkpoint stores, by dataset name: its `datasets` entry, or else the one
    dataset's statistics at the top, under their `dataset` name (UNNAMED_DATASET without one); {} without any."""
    statistics = statistics or {}
    if statistics.get("datasets"):
        return dict(statistics["datasets"])
    if not statistics.get("action"):
        return {}
    return {statistics.get("dataset") or UNNAMED_DATASET: {k: v for k, v in statistics.items() if k != "dataset"}}


def select_statistics(statistics: dict | None, unnorm_key: str | None) -> tuple[str | None, dict | None]:
    """(key, that dataset's statistics) to unnormalise actions with: the dataset `unnorm_key` names, or the only
    one where it is None; (None, None) where the checkpoint stores none. A missing key among several datasets and
    an unknown key are ConfigErrors that list the stored keys."""
    stored = dataset_statistics(statistics)
    keys = ", ".join(repr(k) for k in sorted(stored))
    if unnorm_key is not None and not stored:
        raise ConfigError(f"unnorm_key={unnorm_key!r} names statistics, but the checkpoint holds none; expected no "
                          "unnorm_key (its actions are used as the model outputs them).")
    if unnorm_key is None:
        if len(stored) > 1:
            raise ConfigError(f"unnorm_key is not set and the checkpoint holds the statistics of {len(stored)} "
                              f"datasets; expected unnorm_key to name one of {keys}.")
        return next(iter(stored.items()), (None, None))
    if unnorm_key not in stored:
        raise ConfigError(f"unnorm_key={unnorm_key!r} is not among the checkpoint's statistics; expected one of "
                          f"{keys}.")
    return unnorm_key, stored[unnorm_key]


@functools.partial(jax.jit, static_argnums=1)
def center_crop(images: jax.Array, area: float) -> jax.Array:
    """(B, S, S, 3) uint8 -> the centre square holding `area` of the frame, resized back to S x S by bilinear
    sampling, as OpenVLA-style LIBERO evaluation does (`tf.image.crop_and_resize`, corner-aligned) for
    policies trained with random resized crops of that scale. Identity for area 1."""
    if area == 1.0:
        return images
    s = images.shape[1]
    side = area ** 0.5
    start, stop = np.float32((1.0 - side) / 2.0), np.float32((1.0 + side) / 2.0)  # the box, as float32
    scale = (stop - start) * np.float32(s - 1) / np.float32(s - 1)  # (y2 - y1)(H - 1)/(h - 1): TF's float32 order
    coords = start * np.float32(s - 1) + jnp.arange(s, dtype=jnp.float32) * scale  # crop_and_resize's samples
    low = jnp.floor(coords).astype(jnp.int32)
    high = jnp.minimum(low + 1, s - 1)
    frac = coords - low

    def lerp(x: jax.Array, axis: int) -> jax.Array:
        shape = [1] * x.ndim
        shape[axis] = s
        a = jnp.take(x, low, axis=axis)
        return a + (jnp.take(x, high, axis=axis) - a) * frac.reshape(shape)

    out = lerp(lerp(images.astype(jnp.float32), 2), 1)  # across, then down: crop_and_resize's order
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def model_frames(images: jax.Array, size: int, crop_area: float = 1.0) -> jax.Array:
    """Camera frames -> what the model sees: the training resize, then the evaluation centre crop if any."""
    return center_crop(resize_frames(images, size), crop_area)


@dataclasses.dataclass(frozen=True)
class InferenceSettings:
    """How the policy acts; the defaults are the paper's SimplerEnv evaluation settings. Serving and the
    evaluation loop take the same settings."""

    sample_steps: int = 10
    guidance_scale: float = 1.5
    release_guidance: bool = False  # guide only the first action_dim chunk steps, as the release does
    execution: str = "ensemble"  # "ensemble" (SimplerEnv) or "chunk" (LIBERO: execute chunk_steps, then replan)
    horizon: int | None = None  # ensemble horizon; None: the robot's (7 WidowX, 2 Google robot; 7 when serving)
    alpha: float = 0.1
    chunk_steps: int = 8
    crop_area: float = 1.0  # centre crop keeping this fraction of the frame (LIBERO evaluation: 0.9)
    clip_denoised: bool = False  # clip each DDIM step's predicted clean chunk to [-1, 1] (the release does not)

    def check(self, chunk_length: int) -> "InferenceSettings":
        if self.execution not in EXECUTIONS:
            raise ConfigError(f"execution={self.execution!r}; expected one of {EXECUTIONS}.")
        if self.sample_steps < 1:
            raise ConfigError(f"sample_steps={self.sample_steps} must be >= 1.")
        if self.horizon is not None and self.horizon < 1:
            raise ConfigError(f"horizon={self.horizon} must be >= 1.")
        if not 1 <= self.chunk_steps <= chunk_length:
            raise ConfigError(f"chunk_steps={self.chunk_steps} must be in [1, {chunk_length}] (the model's chunk).")
        if not 0.0 < self.crop_area <= 1.0:
            raise ConfigError(f"crop_area={self.crop_area} must be in (0, 1] (the fraction of the frame kept).")
        return self

    def sample_kwargs(self, config: CronusConfig) -> dict[str, Any]:
        return dict(sample_steps=self.sample_steps, guidance_scale=self.guidance_scale,
                    guided_steps=cronus.release_guided_steps(config) if self.release_guidance else None,
                    clip_denoised=self.clip_denoised)


class ActState(NamedTuple):
    """A batch of episodes' history: past features, recent chunks (ensemble), the chunk being executed."""

    fifo: cronus.FeatureFifo
    ensemble: act.EnsembleState
    chunk: jax.Array  # (B, K, A) the newest planned chunk, normalised
    chunk_age: jax.Array  # (B,) int32 steps since it was planned


def act_init(batch: int, config: CronusConfig, horizon: int, settings: InferenceSettings) -> ActState:
    k, a = config.decoder.chunk_length, config.decoder.action_dim
    return ActState(cronus.fifo_init(batch, config, jnp.float32), act.ensemble_init(batch, horizon, k, a),
                    jnp.zeros((batch, k, a)), jnp.full((batch,), settings.chunk_steps, jnp.int32))


def act_reset(state: ActState, new: jax.Array, settings: InferenceSettings) -> ActState:
    """Forget the history of the rows where `new` (episode reset, changed instruction)."""
    return ActState(cronus.fifo_reset(state.fifo, new), act.ensemble_reset(state.ensemble, new), state.chunk,
                    jnp.where(new, settings.chunk_steps, state.chunk_age))


def act_step(model: cronus.CronusVLA, params: Any, state: ActState, images: jax.Array, ids: jax.Array,
             mask: jax.Array, rng: jax.Array, settings: InferenceSettings, bounds: tuple | None = None,
             **sample_kwargs) -> tuple[jax.Array, ActState]:
    """One pure control step on frames at the model's size -> (action (B, A), state); the action is
    unnormalised by `bounds` (`action_bounds`) where given, its gripper left in the dataset convention.

    Ensemble execution: every step runs the backbone on the current frame with the FIFO, samples a chunk
    (DDIM + guidance) and executes the adaptive ensemble of recent chunks. Chunk execution: `chunk_steps`
    actions of each chunk are executed, and the model runs only on steps where some row must replan (a
    real `cond`: rows usually replan together), so the FIFO holds the planning frames' features.
    `sample_kwargs` override the settings' (`unroll` for benchmarks)."""
    sample_kwargs = {**settings.sample_kwargs(model.config), **sample_kwargs}
    if settings.execution == "ensemble":
        chunk, fifo = cronus.policy_step(model, params, state.fifo, images, ids, mask, rng, **sample_kwargs)
        action, ensemble = act.ensemble_step(state.ensemble, chunk, settings.alpha)
        state = ActState(fifo, ensemble, chunk, jnp.zeros_like(state.chunk_age))
    else:
        action, state = _chunk_step(model, params, state, images, ids, mask, rng, settings, sample_kwargs)
    return (action if bounds is None else act.unnormalize(action, *bounds)), state


def _chunk_step(model, params, state: ActState, images, ids, mask, rng, settings: InferenceSettings,
                sample_kwargs: dict) -> tuple[jax.Array, ActState]:
    replan = state.chunk_age >= settings.chunk_steps

    def plan(_):
        chunk, fifo = cronus.policy_step(model, params, state.fifo, images, ids, mask, rng, **sample_kwargs)
        keep = lambda n, o: jnp.where(replan.reshape(replan.shape + (1,) * (o.ndim - 1)), n, o)  # noqa: E731
        return keep(chunk, state.chunk), jax.tree_util.tree_map(keep, fifo, state.fifo)

    chunk, fifo = jax.lax.cond(jnp.any(replan), plan, lambda _: (state.chunk, state.fifo), None)
    age = jnp.where(replan, 0, state.chunk_age)
    action = jnp.take_along_axis(chunk, age[:, None, None], axis=1)[:, 0]
    return action, ActState(fifo, state.ensemble, chunk, age + 1)


class Episode(NamedTuple):
    """One caller's history since its reset, the explicit state that `Policy.episode_step` maps to the next: the
    step's arrays, the instructions they were built for (None before the first step), and the steps taken (the
    diffusion noise's key folds it in)."""

    act: ActState
    instructions: tuple[str, ...] | None
    steps: int

    @property
    def batch(self) -> int:
        return self.act.chunk_age.shape[0]


def episode_nbytes(episode: Episode) -> int:
    """The bytes of an episode's arrays, float32 and int32: per row 4 * ((M - 1)*D + (h + 1)*K*A + 3) for M frames
    (the FIFO's M - 1 past features of width D), h ensembled chunks and the executing one, of K actions of A numbers,
    and three counters. Its instructions are host strings beside them."""
    return sum(leaf.nbytes for leaf in jax.tree_util.tree_leaves(episode.act))


def _tokenizer(spec: dict) -> Any:
    return text.ByteTokenizer() if spec.get("kind") == "bytes" else text.load_tokenizer(spec["path"])


class Policy:
    """`settings` (InferenceSettings) say how it acts: DDIM steps, guidance, ensemble or chunk execution,
    centre crop. The ensemble horizon defaults to WidowX's 7. `dit_kernels`: how the DiT's attentions
    compile, one of DIT_KERNELS (`CronusVLA`; same actions, fewer kernels per step on the GPU).
    `attention`: the backbone's attention, "xla", "cudnn" (cuDNN's fused kernel; NVIDIA GPUs only) or "auto"
    (cuDNN's on an NVIDIA GPU in bf16, else XLA's; `self.attention` is the one chosen). The defaults ("auto"
    attention, the "auto" DiT of `dit.resolved_kernels`, cuBLASLt, serial graphs, separate dots) are the fastest
    measured (BENCHMARKS.md, Inference, "Measurements behind the defaults").
    `unnorm_key`: the dataset of `statistics` whose q01/q99 unnormalise the actions (`select_statistics`), needed
    where the checkpoint stores several; `self.unnorm_key` and `self.unnorm_statistics` are the ones in use.
    `gemms`, `graphs`: how the step's matmuls and CUDA graphs compile on the GPU (`gpu_compiler_options`, whose
    default `dots="separate"` it keeps: no copy of the weights each step). `params` come in the stored layout;
    `self.params` are in the model's inference layout (`cronus.inference_params`), bound to the step whenever they
    are set: where JAX hoists closed-over constants (`constants_are_hoisted`), the step closes over them, so that a
    call hands over only the state and inputs instead of the ~1,000 weight buffers (BENCHMARKS.md, Inference, "The
    host's cost of the weight buffers"); elsewhere they are its first argument, since JAX would embed closed-over weights."""

    def __init__(self, config: CronusConfig, params: Any, tokenizer: Any, prompt_format: str,
                 statistics: dict | None = None, *, settings: InferenceSettings = InferenceSettings(),
                 seed: int = 0, dtype=jnp.bfloat16, dit_kernels: str = "auto", attention: str = "auto",
                 gemms: str = "cublaslt", graphs: str = "serial", unnorm_key: str | None = None):
        self.config, self.tokenizer, self.prompt_format = config, tokenizer, prompt_format
        self.settings = settings.check(config.decoder.chunk_length)
        self.horizon = settings.horizon or 7
        if dit_kernels not in DIT_KERNELS:
            raise ConfigError(f"dit_kernels={dit_kernels!r}; expected one of {', '.join(DIT_KERNELS)}.")
        check_cudnn_here("dit_kernels", dit_kernels, "dit_kernels='auto'")
        self.attention = policy_attention(attention, dtype, config.backbone_head_dims)
        self.model = cronus.CronusVLA(config, dtype, attention_impl=self.attention, dit_kernels=dit_kernels,
                                      inference_layout=True)
        self.rng = jax.random.key(seed)
        self.unnorm_key, self.unnorm_statistics = select_statistics(statistics, unnorm_key)
        self.bounds = action_bounds(self.unnorm_statistics, config.decoder.action_dim)
        self.compiler_options = gpu_compiler_options(gemms, graphs)
        self.closes_over_params = constants_are_hoisted()
        self._step_taking_params = jax.jit(self._pure_step, compiler_options=self.compiler_options)
        self.params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), cronus.inference_params(params))
        self.reset()

    @property
    def params(self) -> Any:
        """The weights, in the model's inference layout; setting them binds the step to the new ones."""
        return self._params

    @params.setter
    def params(self, params: Any) -> None:
        self._params = params
        if self.closes_over_params:  # a new program's trace, whose hoisted constants are these weights
            self._step = jax.jit(lambda *inputs: self._pure_step(params, *inputs),
                                 compiler_options=self.compiler_options)
        else:
            self._step = functools.partial(self._step_taking_params, params)

    @classmethod
    def load(cls, bundle: str | Path, **kwargs) -> "Policy":
        """An exported bundle or a converted CronusVLA directory; `kwargs` are the constructor's (`unnorm_key`)."""
        meta, params = store.load_converted(bundle)
        if meta["kind"] not in ("bundle", "cronus"):
            raise ValueError(f"{bundle} holds a converted {meta['kind']!r}; expected an exported bundle or a "
                             "converted CronusVLA.")
        tokenizer = _tokenizer(meta.get("tokenizer", {"kind": "bytes"}))
        fmt = meta.get("prompt_format") or {"llama": "llama2", "qwen2": "qwen2"}.get(meta["model"]["llm"]["family"])
        return cls(CronusConfig.from_dict(meta["model"]), params, tokenizer, fmt, meta.get("statistics"), **kwargs)

    @classmethod
    def from_workdir(cls, workdir: str | Path, step: int | None = None, **kwargs) -> "Policy":
        """The latest (or `step`'s) checkpoint of a training workdir, as `export` would bundle it (params kept as
        stored); `kwargs` are the constructor's (`unnorm_key`)."""
        from cronus_jax.train import checkpoint

        params, assets = checkpoint.restore_params(workdir, step)
        tok_spec = assets.get("tokenizer", {"kind": "bytes"})
        return cls(CronusConfig.from_dict(assets["model"]), params, _tokenizer(tok_spec),
                   assets.get("prompt_format", "bytes"), assets.get("statistics"), **kwargs)

    def new_episode(self, batch: int = 1) -> Episode:
        """A history of `batch` rows with nothing in it."""
        return Episode(act_init(batch, self.config, self.horizon, self.settings), None, 0)

    def reset(self, batch: int = 1) -> None:
        self.episode = self.new_episode(batch)

    @property
    def state(self) -> ActState:
        """The arrays of `step`'s episode."""
        return self.episode.act

    def prompt(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        ids = [text.prompt_ids(i, self.tokenizer, self.prompt_format) for i in instructions]
        length = -(-max(len(x) for x in ids) // PROMPT_BUCKET) * PROMPT_BUCKET
        return text.pad_batch(ids, self.tokenizer.pad_id, length)

    def _pure_step(self, params, state, images, ids, mask, rng):
        return act_step(self.model, params, state, images, ids, mask, rng, self.settings, self.bounds)

    def prepare(self, images: np.ndarray) -> np.ndarray:
        """(H, W, 3) or (B, H, W, 3) uint8 RGB at any size -> (B, S, S, 3) uint8, what the model sees."""
        images = np.asarray(images)
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(f"image has shape {images.shape} and dtype {images.dtype}; expected uint8 RGB "
                             "(H, W, 3) or (B, H, W, 3).")
        return np.asarray(model_frames(images, self.config.image_size, self.settings.crop_area))

    @property
    def last_chunk(self) -> jax.Array:
        """(B, K, A) the newest planned chunk, normalised."""
        return self.state.chunk

    def step(self, image: np.ndarray, instruction: str | Sequence[str]) -> np.ndarray:
        """-> the action to execute now, (A,) for one image or (B, A) for a batch, unnormalised, with the
        gripper in the dataset convention (1 = open): `episode_step` on this policy's own episode."""
        action, self.episode = self.episode_step(self.episode, image, instruction)
        return action

    def episode_step(self, episode: Episode, image: np.ndarray, instruction: str | Sequence[str]
                     ) -> tuple[np.ndarray, Episode]:
        """One control step of `episode` -> (the action, as `step` returns it, and the next episode), leaving
        `episode` and the policy as they were, so that one policy steps many callers' histories (the server's
        clients). A batch of another size starts a new episode; a changed instruction forgets its rows' history."""
        images = self.prepare(image)
        single = np.asarray(image).ndim == 3
        instructions = (instruction,) * len(images) if isinstance(instruction, str) else tuple(instruction)
        if len(instructions) != len(images):
            raise ValueError(f"{len(images)} images but {len(instructions)} instructions; expected one each.")
        if len(images) != episode.batch:
            episode = self.new_episode(len(images))
        state = episode.act
        if episode.instructions is not None and instructions != episode.instructions:
            changed = jnp.asarray([a != b for a, b in zip(instructions, episode.instructions)])
            state = act_reset(state, changed, self.settings)
        ids, mask = self.prompt(instructions)
        rng = jax.random.fold_in(self.rng, episode.steps)
        action, state = self._step(state, jnp.asarray(images), jnp.asarray(ids), jnp.asarray(mask), rng)
        action = np.asarray(action)
        return (action[0] if single else action), Episode(state, instructions, episode.steps + 1)
