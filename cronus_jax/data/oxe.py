"""Per-dataset standardisation: one registry entry per dataset name, mapping its RLDS steps to the canonical
form the pipeline trains on, following OpenVLA's Open X-Embodiment standardisation
(https://github.com/openvla/openvla), as the CronusVLA paper's post-training does (appendix "Post-training Details"):

- primary image (and optionally a wrist image), as the name of a `steps/observation` key;
- proprio (T, P) float32;
- a 7-D action (T, 7) float32: xyz delta, roll/pitch/yaw delta, gripper absolute with 1 = open, 0 = closed;
- the instruction, as the path of a step-level text field.

The numeric transforms are plain numpy on one trajectory's step arrays, so they are tested directly; the
pipeline calls them per trajectory. A transform may keep only the first T' <= T steps (bridge relabelling
drops the last one); images and instructions are cut to the same T'.

Generated datasets (`python -m cronus_jax.data.generate`) are named `sim_<suite>` and use the layout and the
standardisation of the real robot their suite mirrors: `sim_widowx_bridge` is bridge, `sim_google_*` is
fractal, `sim_libero_*` is LIBERO.

A dataset outside the registry is declared in a file instead (cronus_jax/data/declared.py): its entry has the
layout `declared`, the field widths the declaration needs, and the declaration itself in its statistics' key.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

import numpy as np

from cronus_jax.data import DatasetError

Fields = Mapping[str, np.ndarray]
Transform = Callable[[Fields], tuple[np.ndarray, np.ndarray]]

# The six motion dims are deltas, the gripper is an absolute command (this also decides padding past the end).
ABSOLUTE_GRIPPER_ONLY = (False,) * 6 + (True,)
DECLARED_LAYOUT = "declared"  # the layout of an entry made from a declaration file, not from this registry


@dataclasses.dataclass(frozen=True)
class Standardization:
    name: str  # the robot family: "bridge", "fractal" or "libero"
    layout: str  # the on-disk feature layout (cronus_jax.data.writer.LAYOUTS / rlds.REQUIRED)
    cameras: Mapping[str, str | None]  # canonical camera -> steps/observation key (None: this robot has none)
    instruction: str  # path under `steps` of the step-level instruction text
    fields: tuple[str, ...]  # paths under `steps` of the numeric arrays `transform` reads
    transform: Transform  # fields -> (action (T', 7), proprio (T', P)); the first T' steps are kept
    revision: int = 1  # bump when `transform` changes, so cached statistics are recomputed
    absolute_action_mask: tuple[bool, ...] = ABSOLUTE_GRIPPER_ONLY
    # Declared entries only: the least number of entries each 1-D field of `fields` must have (the registry's
    # layouts fix their shapes in rlds.REQUIRED), and the canonical declaration, which the statistics depend on.
    widths: Mapping[str, int] = dataclasses.field(default_factory=dict)
    declaration: Mapping[str, Any] | None = None

    @property
    def normalization_mask(self) -> tuple[bool, ...]:
        """BOUNDS_Q99 normalises the relative dims and leaves the absolute gripper as it is (0 / 1)."""
        return tuple(not a for a in self.absolute_action_mask)

    def fingerprint(self) -> dict:
        """What the statistics depend on, for their cache key."""
        key = {"standardization": self.name, "revision": self.revision, "fields": list(self.fields),
               "mask": list(self.normalization_mask)}
        if self.declaration is not None:  # the registry's keys stay as they were, so their caches stay valid
            key["declaration"] = dict(self.declaration)
        return key


# ----------------------------------------------------------------------------------------------------
# Gripper conventions


def binarize_gripper(gripper: np.ndarray, open_above: float = 0.95, closed_below: float = 0.05) -> np.ndarray:
    """Continuous absolute gripper (1 open, 0 closed) -> exactly {0, 1}, as OpenVLA does for bridge: values
    between the thresholds are in transit, so each takes the state that is reached after it (a backward scan).
    A trajectory that ends in transit takes its last value rounded at 0.5 (OpenVLA keeps the raw value there;
    rounding keeps the output binary)."""
    g = np.asarray(gripper, np.float32)
    out = np.empty_like(g)
    carry = np.float32(g[-1] > 0.5) if len(g) else np.float32(1.0)
    for i in range(len(g) - 1, -1, -1):
        if g[i] > open_above:
            carry = np.float32(1.0)
        elif g[i] < closed_below:
            carry = np.float32(0.0)
        out[i] = carry
    return out


def relative_to_absolute_gripper(command: np.ndarray, threshold: float = 0.1) -> np.ndarray:
    """RT-1's relative gripper command (+1 close, -1 open, |c| <= threshold hold) -> absolute, 1 = open.

    Each step takes the state its latest command sets (its own included). Before the first command the gripper
    is in the opposite state, because a command is never redundant; with no command at all it stays open."""
    c = np.asarray(command, np.float32)
    commanded = np.where(c < -threshold, 1.0, np.where(c > threshold, 0.0, np.nan)).astype(np.float32)
    given = np.flatnonzero(~np.isnan(commanded))
    state = np.float32(1.0 - commanded[given[0]]) if len(given) else np.float32(1.0)
    out = np.empty_like(c)
    for i, value in enumerate(commanded):
        if not np.isnan(value):
            state = value
        out[i] = state
    return out


def wrap_angle(delta: np.ndarray) -> np.ndarray:
    """An angle difference folded into [-pi, pi): roll near +-pi must not turn into a 2 pi jump."""
    return ((delta + np.pi) % (2 * np.pi) - np.pi).astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# The three robot families


def bridge_transform(fields: Fields) -> tuple[np.ndarray, np.ndarray]:
    """WidowX (bridge_dataset 1.0.0), OpenVLA's convention: binarise the gripper, then relabel the motion as
    the difference of consecutive reached states (the commanded deltas of the teleoperator are not what the arm
    did). The last step has no next state (and carries a zero action), so it is dropped."""
    state = np.asarray(fields["observation/state"], np.float32)
    action = np.asarray(fields["action"], np.float32)
    gripper = binarize_gripper(action[:, 6])
    move = state[1:, :6] - state[:-1, :6]
    move[:, 3:6] = wrap_angle(move[:, 3:6])
    relabelled = np.concatenate([move, gripper[:-1, None]], axis=1)
    return relabelled.astype(np.float32), state[:-1]


def fractal_transform(fields: Fields) -> tuple[np.ndarray, np.ndarray]:
    """Google robot (fractal20220817_data 0.1.0, RT-1): world_vector, rotation_delta, then the relative gripper
    command turned absolute with 1 = open. Proprio: the reached tool pose (xyz + quaternion) and gripper_closed."""
    action = np.concatenate([
        np.asarray(fields["action/world_vector"], np.float32),
        np.asarray(fields["action/rotation_delta"], np.float32),
        relative_to_absolute_gripper(np.asarray(fields["action/gripper_closedness_action"])[:, 0])[:, None],
    ], axis=1)
    proprio = np.concatenate([np.asarray(fields["observation/base_pose_tool_reached"], np.float32),
                              np.asarray(fields["observation/gripper_closed"], np.float32)], axis=1)
    return action, proprio


def libero_transform(fields: Fields) -> tuple[np.ndarray, np.ndarray]:
    """Franka (LIBERO *_no_noops): the gripper is -1 open / +1 close, so 1 - clip(g, 0, 1) gives 1 = open."""
    action = np.asarray(fields["action"], np.float32).copy()
    action[:, 6] = 1.0 - np.clip(action[:, 6], 0.0, 1.0)
    return action, np.asarray(fields["observation/state"], np.float32)


BRIDGE = Standardization(
    "bridge", "bridge", {"primary": "image_0", "wrist": "image_3"}, "language_instruction",
    ("observation/state", "action"), bridge_transform)
FRACTAL = Standardization(
    "fractal", "fractal", {"primary": "image", "wrist": None}, "observation/natural_language_instruction",
    ("action/world_vector", "action/rotation_delta", "action/gripper_closedness_action",
     "observation/base_pose_tool_reached", "observation/gripper_closed"), fractal_transform)
LIBERO = Standardization(
    "libero", "libero", {"primary": "image", "wrist": "wrist_image"}, "language_instruction",
    ("observation/state", "action"), libero_transform)

BY_LAYOUT = {s.layout: s for s in (BRIDGE, FRACTAL, LIBERO)}

DATASETS: dict[str, Standardization] = {
    "bridge_dataset": BRIDGE,
    "fractal20220817_data": FRACTAL,
    "libero_spatial_no_noops": LIBERO,
    "libero_object_no_noops": LIBERO,
    "libero_goal_no_noops": LIBERO,
    "libero_10_no_noops": LIBERO,
}

GENERATED_PREFIX = "sim_"


def layout_for_suite(suite: str) -> str:
    """Which real robot's layout a simulator suite's demonstrations are written in."""
    if suite == "widowx_bridge":
        return "bridge"
    if suite.startswith("google_"):
        return "fractal"
    if suite.startswith("libero_"):
        return "libero"
    raise DatasetError(f"unknown suite {suite!r}; expected 'widowx_bridge', 'google_<task>' or 'libero_<suite>'.")


def generated_dataset_name(suite: str) -> str:
    layout_for_suite(suite)  # checks the suite
    return GENERATED_PREFIX + suite


def standardization(name: str, declared: Mapping[str, Standardization] | None = None) -> Standardization:
    """The entry of a dataset name: a declared one (cronus_jax/data/declared.py) of that name, else the registry's
    (a real OXE/LIBERO name, or `sim_<suite>` for generated data)."""
    if declared and name in declared:
        return declared[name]
    if name in DATASETS:
        return DATASETS[name]
    if name.startswith(GENERATED_PREFIX):
        try:
            return BY_LAYOUT[layout_for_suite(name[len(GENERATED_PREFIX):])]
        except DatasetError:
            pass
    raise DatasetError(f"no standardisation is registered for dataset {name!r}; expected one of "
                       f"{sorted(DATASETS)}, a generated 'sim_<suite>' name (sim_widowx_bridge, sim_google_*, "
                       "sim_libero_*), or a declaration of that name in a file given by data.declarations "
                       "(docs/data.md).")
