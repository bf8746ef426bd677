"""The training loop: validate the config, build the mesh and the sharded state, resume or initialise,
then step, log, checkpoint, and stop cleanly on SIGTERM or on a non-finite loss."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import signal
import time
from pathlib import Path
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax.data import make_source
from cronus_jax.model import cronus
from cronus_jax.model.config import ATTENTION_CHOICES, ConfigError, CronusConfig
from cronus_jax.model.layers import REMAT_POLICIES, Implementation, resolve_attention
from cronus_jax.train import checkpoint, optim, sharding
from cronus_jax.train.config import check_domains
from cronus_jax.train.state import STAGES, TrainState, init_state, train_step

PRECISIONS = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
MODEL_PARTS = ("backbone", "modulator", "dit", "uncondition")


class TrainingDiverged(RuntimeError):
    """The loss or the gradient became NaN/Inf; the message names the step and the checkpoint kept."""


class BatchSource(Protocol):
    def batch(self, step: int, size: int) -> Any: ...


@dataclasses.dataclass(frozen=True)
class Plan:
    """Everything the config decides, checked before anything is compiled."""

    stage: str
    model_config: CronusConfig
    steps: int
    batch_size: int
    local_batch: int
    dtype: Any
    attention: str  # the backbone's: train.attention with "auto" resolved for the step's devices


def plan(config: Any, devices=None) -> Plan:
    """`devices`: those the mesh will span (default: all of them)."""
    if config.stage not in STAGES:
        raise ConfigError(f"stage={config.stage!r}; expected one of {STAGES}.")
    model_config = CronusConfig.from_dict(config.model)
    check_domains(config)
    steps, batch = int(config.train.steps), int(config.data.batch_size)
    optim.check_optim(config.optim, steps)
    if config.train.precision not in PRECISIONS:
        raise ConfigError(f"train.precision={config.train.precision!r}; expected one of {tuple(PRECISIONS)}.")
    first_device = (jax.devices() if devices is None else devices)[0]  # the step's devices, not the default backend
    devices, processes = jax.device_count() if devices is None else len(devices), jax.process_count()
    if batch < 1 or batch % devices:
        raise ConfigError(f"data.batch_size={batch} must be a positive multiple of the {devices} devices.")
    if config.train.attention not in ATTENTION_CHOICES:
        raise ConfigError(f"train.attention={config.train.attention!r}; expected one of {ATTENTION_CHOICES}.")
    if config.train.remat_policy not in REMAT_POLICIES:
        raise ConfigError(f"train.remat_policy={config.train.remat_policy!r}; expected one of {REMAT_POLICIES}.")
    if config.train.attention == "cudnn" and (first_device.platform != "gpu" or config.train.precision == "float32"):
        raise ConfigError("train.attention='cudnn' needs an NVIDIA GPU and train.precision=bfloat16; use 'xla'.")
    dtype = PRECISIONS[config.train.precision]
    for part in config.init.parts:
        if part not in MODEL_PARTS:
            raise ConfigError(f"init.parts has {part!r}; expected some of {MODEL_PARTS}.")
    if config.init.checkpoint and not Path(config.init.checkpoint).exists():
        raise ConfigError(f"init.checkpoint={config.init.checkpoint!r} does not exist; expected a training "
                          "workdir or a converted-weights directory.")
    return Plan(config.stage, model_config, steps, batch, batch // processes, dtype,
                resolve_attention(config.train.attention, first_device, dtype,
                                  model_config.backbone_head_dims))


def check_batch(batch: Any, p: Plan, step: int) -> None:
    """Raise a one-sentence ValueError unless a source's batch is what the step takes: the stage's batch type with
    `p.local_batch` rows, and at stage 1 at most `action_dim` targets a row. The row count and the targets are checked
    here, on the host, because inside the step a wrong count fails as a sharding error and extra targets only as a
    NaN loss (`cronus.pretrain_loss`)."""
    expected = cronus.PretrainBatch if p.stage == "pretrain" else cronus.PostTrainBatch
    where = f"the data source's batch for step {step}"
    if not isinstance(batch, expected):
        raise ValueError(f"{where} is a {type(batch).__name__}; stage={p.stage!r} takes a cronus.{expected.__name__}.")
    for name, value in batch._asdict().items():
        rows = np.shape(value)[0] if np.ndim(value) else None
        if rows != p.local_batch:
            raise ValueError(f"{where} has {name} of shape {np.shape(value)}; expected {p.local_batch} rows, "
                             f"this process's share of data.batch_size={p.batch_size}.")
    if p.stage == "pretrain":
        targets = np.asarray(batch.target_mask, bool)[:, 1:].sum(axis=1)  # column 0 can never be a target
        allowed = p.model_config.decoder.action_dim
        if targets.max(initial=0) > allowed:
            row = int(np.argmax(targets))
            raise ValueError(f"{where} has {int(targets[row])} target tokens in row {row}; expected at most "
                             f"action_dim={allowed}, one a dimension of the action (cronus.append_actions).")


def load_init_params(path: str) -> Any:
    """Params of a training workdir (its latest checkpoint) or a converted-weights directory, as stored
    (an earlier stage may differ in shape; `take_parts` checks the parts that are taken)."""
    root = Path(path)
    if (root / "config.json").is_file():
        from cronus_jax.weights import store

        meta, params = store.load_converted(root)
        if meta["kind"] != "cronus":
            raise ConfigError(f"init.checkpoint={path} holds a converted {meta['kind']!r}, not a whole CronusVLA.")
        return params
    params, _ = checkpoint.restore_params(root)
    return params


def take_parts(fresh: Any, loaded: Any, parts: tuple[str, ...], path: str) -> Any:
    """`fresh` with the named top-level parts replaced by `loaded`'s, shapes checked leaf by leaf."""
    out = dict(fresh["params"])
    for part in parts:
        if part not in loaded["params"]:
            raise ConfigError(f"init.checkpoint={path} has no {part!r} parameters.")
        want = jax.tree_util.tree_map(lambda x: (tuple(x.shape), str(x.dtype)), fresh["params"][part])
        got = jax.tree_util.tree_map(lambda x: (tuple(np.shape(x)), str(x.dtype)), loaded["params"][part])
        if jax.tree_util.tree_structure(want) != jax.tree_util.tree_structure(got) or want != got:
            raise ConfigError(f"init.checkpoint={path}: its {part!r} parameters do not match this config's "
                              "shapes; check the model variant, frame count and chunk length.")
        out[part] = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), loaded["params"][part])
    return {"params": out}


class _Preemption:
    """Turns SIGTERM into a flag the loop checks after each step, so it can save before exiting."""

    def __init__(self):
        self.requested = False

    def __enter__(self):
        self._previous = signal.signal(signal.SIGTERM, self._handle)
        return self

    def _handle(self, signum, frame):
        self.requested = True

    def __exit__(self, *exc):
        signal.signal(signal.SIGTERM, self._previous)


def _assets(config: Any, p: Plan) -> dict[str, Any]:
    return {"config": config.to_dict(), "model": p.model_config.to_dict(),
            "tokenizer": {"kind": "bytes"}, "prompt_format": "bytes", "statistics": {}}  # the synthetic source's;
    # an RLDS source replaces the last three with its own (see _train)


@dataclasses.dataclass(frozen=True)
class Setup:
    """What one compiled training program needs: the model, optimiser and state layout on a mesh."""

    plan: Plan
    mesh: Any
    model: cronus.CronusVLA
    tx: Any
    schedule: Any
    make_state: Any  # params or None -> TrainState
    abstract_state: Any
    state_shardings: Any
    step_fn: Any  # jitted (state, batch) -> (state, metrics), state donated


def setup(config: Any, devices=None) -> Setup:
    p = plan(config, devices)
    mesh = sharding.make_mesh(int(config.train.mesh.data), int(config.train.mesh.fsdp), devices)
    model = cronus.CronusVLA(p.model_config, Implementation(
        p.dtype, remat=config.train.remat_policy if config.train.remat else False, attention=p.attention,
        scan_layers=bool(config.train.scan_layers), split_projection_rows=int(config.train.split_projection_rows) or None))
    tx, schedule = optim.make_optimizer(config.optim, p.steps, cronus.abstract_params(model))
    ema_decay = config.optim.ema_decay
    make_state = functools.partial(init_state, model, tx, int(config.seed), ema_decay is not None)
    abstract_state = jax.eval_shape(lambda: make_state(None))
    state_shardings = sharding.state_shardings(mesh, abstract_state)
    step_fn = jax.jit(functools.partial(train_step, model=model, tx=tx, schedule=schedule, stage=p.stage,
                                        ema_decay=ema_decay),
                      in_shardings=(state_shardings, sharding.batch_sharding(mesh)),
                      out_shardings=(state_shardings, None), donate_argnums=0)
    return Setup(p, mesh, model, tx, schedule, make_state, abstract_state, state_shardings, step_fn)


def initial_state(s: Setup, config: Any) -> TrainState:
    """Fresh, or with some parts taken from an earlier run / converted weights (`init.checkpoint`)."""
    params = None
    if config.init.checkpoint:
        fresh = cronus.run_once(lambda r: cronus.init_params(s.model, r), jax.random.PRNGKey(int(config.seed) + 1))
        loaded = load_init_params(config.init.checkpoint)
        params = take_parts(fresh, loaded, tuple(config.init.parts), config.init.checkpoint)
    return cronus.run_once(s.make_state, params, out_shardings=s.state_shardings)


def train(config: Any, workdir: str | Path, source: BatchSource | None = None, progress: bool = True) -> dict:
    """Runs (or resumes) training; returns the last logged metrics. SIGTERM at any point after the call
    starts makes it save after the step in flight and return."""
    with _Preemption() as preempt:
        return _train(config, Path(workdir), source, progress, preempt)


def _train(config: Any, workdir: Path, source: BatchSource | None, progress: bool, preempt: "_Preemption") -> dict:
    s = setup(config)
    p, mesh = s.plan, s.mesh
    if source is None:  # its data.* checks run before anything is written
        source = make_source(config.data, p.stage, p.model_config, jax.process_index(), jax.process_count())
    workdir.mkdir(parents=True, exist_ok=True)
    mgr = checkpoint.manager(workdir, int(config.train.keep_last), config.train.keep_every)
    if mgr.latest_step() is not None:
        abstract = jax.tree_util.tree_map(lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
                                          s.abstract_state, s.state_shardings)
        start, state = checkpoint.restore_state(mgr, abstract)
    else:
        start, state = 0, initial_state(s, config)
    step_fn = s.step_fn
    writer = _writer(workdir / "tensorboard")
    assets = {**_assets(config, p), **getattr(source, "assets", {})}  # a dataset source adds its statistics
    bar = _progress(p.steps, start, progress)
    last: dict = {}
    window_start, window_steps = time.perf_counter(), 0
    for step in range(start, p.steps):
        local = source.batch(step, p.local_batch)
        check_batch(local, p, step)
        batch = sharding.put_batch(mesh, local)
        state, metrics = step_fn(state, batch)
        window_steps += 1
        done = step + 1
        should_log = done % int(config.train.log_every) == 0 or done == p.steps or preempt.requested
        should_save = done % int(config.train.checkpoint_every) == 0 or done == p.steps or preempt.requested
        if should_log or should_save:
            values = {k: float(v) for k, v in jax.device_get(metrics).items()}
            if not all(math.isfinite(values[k]) for k in ("loss", "grad_norm")):
                kept = mgr.latest_step()
                raise TrainingDiverged(
                    f"training diverged at step {done}: loss={values['loss']}, grad_norm={values['grad_norm']}; "
                    f"nothing was saved after it, and the last good checkpoint "
                    f"({'step ' + str(kept) if kept is not None else 'none'}) is kept in {workdir / 'checkpoints'}.")
            elapsed = time.perf_counter() - window_start
            values["step_time_s"] = elapsed / window_steps
            values["samples_per_s"] = p.batch_size * window_steps / elapsed
            window_start, window_steps = time.perf_counter(), 0
            last = {"step": done, **values}
            for key, value in values.items():
                writer.add_scalar(f"train/{key}", value, done)
            writer.flush()
            with open(workdir / "metrics.jsonl", "a") as f:  # the same numbers, for scripts and plots
                f.write(json.dumps(last) + "\n")
            bar.set_postfix(loss=f"{values['loss']:.4f}")
        if should_save:
            checkpoint.save(mgr, done, state, assets)
        bar.update(1)
        if preempt.requested:
            break
    bar.close()
    writer.close()
    mgr.close()
    return last


def _writer(path: Path):
    from tensorboardX import SummaryWriter

    return SummaryWriter(str(path))


def _progress(total: int, start: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, disable=not enabled, unit="step", dynamic_ncols=True)
