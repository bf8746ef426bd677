"""One walker between a flat source state dict (`{key: array}`) and a nested parameter tree.

An importer describes its checkpoint as a table of `Rule`s, one per tensor: the source key, the parameter
path, the source shape and the `Transform` between the two layouts. The table is built from the model
config (which sets every shape), so a rule names one key, not a pattern. `state_to_tree` applies a table to
a state dict and `tree_to_state` applies it back; each returns what it built and a `Report` of every
missing, mis-shaped and unexpected entry, which `Report.raise_if_any` turns into one ValueError sentence.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

Shape = tuple[int, ...]
TreePath = tuple[str, ...]  # keys from the tree's root to a leaf


@dataclasses.dataclass(frozen=True)
class Transform:
    """How a source tensor's axes map onto the parameter's: `axes[i]` is the source axis that becomes the
    parameter's axis i; None copies the tensor as it is."""

    name: str
    axes: tuple[int, ...] | None = None

    def tree_shape(self, shape: Shape) -> Shape:
        return shape if self.axes is None else tuple(shape[a] for a in self.axes)

    def to_tree(self, value: np.ndarray) -> np.ndarray:
        return value if self.axes is None else np.ascontiguousarray(value.transpose(self.axes))

    def to_state(self, value: np.ndarray) -> np.ndarray:
        return value if self.axes is None else np.ascontiguousarray(value.transpose(np.argsort(self.axes)))


COPY = Transform("copy")
LINEAR = Transform("linear", (1, 0))  # torch Linear weights are (out, in); flax Dense kernels (in, out)
CONV = Transform("conv", (2, 3, 1, 0))  # torch Conv2d weights are OIHW; flax Conv kernels HWIO


@dataclasses.dataclass(frozen=True)
class Rule:
    """The source tensor `key` of `shape` is the parameter at `path`, through `transform`."""

    key: str
    path: TreePath
    shape: Shape
    transform: Transform = COPY


def linear_rules(key: str, path: TreePath, out_features: int, in_features: int, bias: bool = True) -> list[Rule]:
    """A torch `nn.Linear` at `key` (`.weight`, `.bias`) as a flax `nn.Dense` at `path` (`kernel`, `bias`)."""
    rules = [Rule(f"{key}.weight", path + ("kernel",), (out_features, in_features), LINEAR)]
    if bias:
        rules.append(Rule(f"{key}.bias", path + ("bias",), (out_features,)))
    return rules


@dataclasses.dataclass(frozen=True)
class Missing:
    name: str
    expected: Shape

    def __str__(self) -> str:
        return f"{self.name} {self.expected}"


@dataclasses.dataclass(frozen=True)
class MisShaped:
    """`reason`: what is wrong, where the two shapes alone do not say it."""

    name: str
    found: Shape
    expected: Shape
    reason: str = ""

    def __str__(self) -> str:
        if self.reason:
            return f"{self.name}: {self.reason}"
        return f"{self.name}: shape {self.found}, expected {self.expected}"


@dataclasses.dataclass(frozen=True)
class Unexpected:
    name: str
    found: Shape
    reason: str = ""

    def __str__(self) -> str:
        return f"{self.name} {self.found}" + (f" ({self.reason})" if self.reason else "")


@dataclasses.dataclass
class Report:
    """Every entry a walk could not place, in the order met."""

    missing: list[Missing] = dataclasses.field(default_factory=list)
    mis_shaped: list[MisShaped] = dataclasses.field(default_factory=list)
    unexpected: list[Unexpected] = dataclasses.field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.missing or self.mis_shaped or self.unexpected)

    def sentence(self, what: str) -> str:
        """`what` (the input and what it should have matched), then every problem, grouped by kind."""
        parts = []
        if self.missing:
            parts.append(f"missing keys: {', '.join(map(str, self.missing))}")
        if self.mis_shaped:
            parts.append(f"wrong shapes: {'; '.join(map(str, self.mis_shaped))}")
        if self.unexpected:
            parts.append(f"unexpected keys: {', '.join(map(str, self.unexpected))}")
        return f"{what} ({'. '.join(parts)})."

    def raise_if_any(self, what: str) -> None:
        if self:
            raise ValueError(self.sentence(what))


def state_to_tree(state: Mapping[str, Any], rules: Sequence[Rule], *, allow_unused: Sequence[str] = ()
                  ) -> tuple[dict[str, Any], Report]:
    """The parameter tree `rules` build from `state` (numpy, dtypes kept), and a report naming each rule's key
    absent from `state` or of another shape, and each key of `state` no rule reads (unless it starts with one
    of `allow_unused`)."""
    report = Report()
    tree: dict[str, Any] = {}
    for rule in rules:
        if rule.key not in state:
            report.missing.append(Missing(rule.key, rule.shape))
            continue
        value = np.asarray(state[rule.key])
        if value.shape != rule.shape:
            report.mis_shaped.append(MisShaped(rule.key, value.shape, rule.shape))
            continue
        _set(tree, rule.path, rule.transform.to_tree(value))
    read = {rule.key for rule in rules}
    allowed = tuple(allow_unused)
    report.unexpected += [Unexpected(key, np.shape(value)) for key, value in state.items()
                          if key not in read and not key.startswith(allowed)]
    return tree, report


def tree_to_state(tree: Mapping[str, Any], rules: Sequence[Rule], *, allow_unused: Sequence[str] = ()
                  ) -> tuple[dict[str, np.ndarray], Report]:
    """The inverse of `state_to_tree`: the state dict `rules` write from `tree`, and a report naming (by their
    "a/b/c" paths) each rule's parameter absent from `tree` or of another shape, and each leaf of `tree` no rule
    reads (unless its path starts with one of `allow_unused`)."""
    report = Report()
    state: dict[str, np.ndarray] = {}
    for rule in rules:
        name, expected = "/".join(rule.path), rule.transform.tree_shape(rule.shape)
        leaf = _get(tree, rule.path)
        if leaf is None:
            report.missing.append(Missing(name, expected))
            continue
        value = np.asarray(leaf)
        if value.shape != expected:
            report.mis_shaped.append(MisShaped(name, value.shape, expected))
            continue
        state[rule.key] = rule.transform.to_state(value)
    read = {rule.path for rule in rules}
    allowed = tuple(allow_unused)
    report.unexpected += [Unexpected("/".join(path), np.shape(leaf)) for path, leaf in _leaves(tree)
                          if path not in read and not "/".join(path).startswith(allowed)]
    return state, report


def _set(tree: dict[str, Any], path: Iterable[str], value: Any) -> None:
    *parents, leaf = path
    for name in parents:
        tree = tree.setdefault(name, {})
    tree[leaf] = value


def _get(tree: Any, path: TreePath) -> Any:
    """The leaf at `path`, or None where the tree has no such entry."""
    for name in path:
        if not isinstance(tree, Mapping) or name not in tree:
            return None
        tree = tree[name]
    return tree


def _leaves(tree: Any, path: TreePath = ()) -> Iterator[tuple[TreePath, Any]]:
    if isinstance(tree, Mapping):
        for key, value in tree.items():
            yield from _leaves(value, path + (str(key),))
    else:
        yield path, tree
