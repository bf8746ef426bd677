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

import functools
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax import text
from cronus_jax.inference.compile import check_cudnn_here, constants_are_hoisted, gpu_compiler_options, policy_attention
from cronus_jax.inference.frames import model_frames
from cronus_jax.inference.settings import InferenceSettings
from cronus_jax.inference.statistics import action_bounds, select_statistics
from cronus_jax.inference.step import ActState, act_init, act_reset, act_step
from cronus_jax.model import cronus
from cronus_jax.model.config import DIT_KERNELS, ConfigError, CronusConfig
from cronus_jax.model.layers import Implementation
from cronus_jax.weights import store

PROMPT_BUCKET = 32  # prompts are padded to a multiple of this, so few programs are compiled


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
        self.model = cronus.CronusVLA(config, Implementation(dtype, attention=self.attention, dit_kernels=dit_kernels,
                                                             inference_layout=True))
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
