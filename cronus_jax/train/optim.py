"""The optimiser: AdamW with the release's defaults, global-norm clipping, optional freezing and learning-rate
scales by parameter path, gradient accumulation, and the learning-rate schedule."""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Sequence

import jax
import optax

from cronus_jax.model.config import (
    NON_NEGATIVE, NON_NEGATIVE_INT, POSITIVE, POSITIVE_INT, ConfigError, Domain, check_fields)

SCHEDULES = ("constant", "linear", "cosine")
DECAY_RATE = Domain(low=0, high=1, high_open=True)  # Adam's betas, the EMA's decay: at 1 the average never moves
OPTIM_DOMAINS = {
    "lr": POSITIVE, "warmup_steps": NON_NEGATIVE_INT, "clip": POSITIVE, "weight_decay": NON_NEGATIVE,
    "b1": DECAY_RATE, "b2": DECAY_RATE, "eps": POSITIVE, "grad_accum": POSITIVE_INT,
    "ema_decay": dataclasses.replace(DECAY_RATE, none_means="no EMA of the parameters"),
}
LR_SCALE = NON_NEGATIVE  # 0 trains a part with no update at all, as freezing it does


def check_optim(optim: Any, total_steps: int) -> None:
    """Raise a one-sentence ConfigError naming the first `optim.*` value outside its domain: every numeric field,
    the schedule, the lr_scales entries, and a warm-up that would last all `total_steps` of the run."""
    check_fields("optim", optim, OPTIM_DOMAINS)
    if optim.schedule not in SCHEDULES:
        raise ConfigError(f"optim.schedule={optim.schedule!r}; expected one of {SCHEDULES}.")
    if optim.warmup_steps and optim.warmup_steps >= total_steps:
        raise ConfigError(f"optim.warmup_steps={optim.warmup_steps} must be < train.steps={total_steps}, or the "
                          "learning rate never reaches optim.lr.")
    parse_lr_scales(optim.get("lr_scales", ""))


def learning_rate(optim: Any, total_steps: int) -> optax.Schedule:
    """lr with optional linear warm-up, then constant, linear decay to 0, or cosine decay to 0."""
    lr, warmup = float(optim.lr), int(optim.warmup_steps)
    decay_steps = max(total_steps - warmup, 1)
    main = {"constant": optax.constant_schedule(lr),
            "linear": optax.linear_schedule(lr, 0.0, decay_steps),
            "cosine": optax.cosine_decay_schedule(lr, decay_steps)}[optim.schedule]
    if warmup <= 0:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, lr, warmup), main], [warmup])


def path_string(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def frozen_labels(params: Any, patterns: Sequence[str]) -> Any:
    """'frozen' for every parameter whose path ('params/backbone/vision/...') matches a pattern, else 'train'."""
    compiled = []
    for p in patterns:
        try:
            compiled.append(re.compile(p))
        except re.error as e:
            raise ConfigError(f"optim.freeze pattern {p!r} is not a valid regular expression ({e}).") from None
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "frozen" if any(c.search(path_string(path)) for c in compiled) else "train", params)


def parse_lr_scales(text: str) -> tuple[tuple[str, float], ...]:
    """'pattern=scale,...' (patterns are regexes over 'params/backbone/...') -> ((pattern, scale), ...)."""
    out = []
    for entry in (e.strip() for e in str(text or "").split(",")):
        if not entry:
            continue
        pattern, sep, value = entry.rpartition("=")
        try:
            scale = float(value) if sep and pattern else float("nan")
        except ValueError:
            scale = float("nan")
        if not LR_SCALE.holds(scale):
            raise ConfigError(f"optim.lr_scales entry {entry!r}; expected 'pattern=scale' with a scale "
                              f"{LR_SCALE.describe()}, e.g. 'backbone=0.1'.")
        try:
            re.compile(pattern)
        except re.error as e:
            raise ConfigError(f"optim.lr_scales pattern {pattern!r} is not a valid regular expression ({e}).") from None
        out.append((pattern, scale))
    return tuple(out)


def part_labels(params: Any, freeze: Sequence[str], lr_scales: Sequence[tuple[str, float]]) -> Any:
    """Each parameter's optimiser: 'frozen' where a freeze pattern matches its path, else 'lr*<scale>' of the first
    lr_scales pattern that matches (scale 1 where none does)."""
    frozen = frozen_labels(params, freeze)

    def label(path, frozen_label):
        if frozen_label == "frozen":
            return "frozen"
        name = path_string(path)
        return f"lr*{next((s for p, s in lr_scales if re.search(p, name)), 1.0):g}"

    return jax.tree_util.tree_map_with_path(label, frozen)


def make_optimizer(optim: Any, total_steps: int, params: Any) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """-> (the transformation, its lr schedule). `params` may be abstract (only paths are read)."""
    check_optim(optim, total_steps)
    schedule = learning_rate(optim, total_steps)

    def adamw(scale: float) -> optax.GradientTransformation:
        lr = schedule if scale == 1.0 else (lambda step: scale * schedule(step))
        return optax.adamw(lr, b1=float(optim.b1), b2=float(optim.b2), eps=float(optim.eps),
                           weight_decay=float(optim.weight_decay))

    lr_scales = parse_lr_scales(optim.get("lr_scales", ""))
    labels = part_labels(params, tuple(optim.freeze), lr_scales)
    names = set(jax.tree_util.tree_leaves(labels))
    if names == {"frozen"}:
        raise ConfigError(f"optim.freeze={list(optim.freeze)} freezes every parameter; nothing would train.")
    if names == {"lr*1"}:
        tx = optax.chain(optax.clip_by_global_norm(float(optim.clip)), adamw(1.0))
    else:  # one AdamW per learning-rate scale; the clip's norm is global over the parameters that train
        per_part = lambda trained: optax.multi_transform(  # noqa: E731
            {n: optax.set_to_zero() if n == "frozen" else trained(n) for n in names}, labels)
        tx = optax.chain(per_part(lambda n: optax.identity()), optax.clip_by_global_norm(float(optim.clip)),
                         per_part(lambda n: adamw(float(n[3:]))))
    if int(optim.grad_accum) > 1:
        tx = optax.MultiSteps(tx, every_k_schedule=int(optim.grad_accum))
    return tx, schedule
