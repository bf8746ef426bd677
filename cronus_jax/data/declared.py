"""Declaring a dataset's standardisation in a file instead of coding it in the registry (cronus_jax/data/oxe.py).

A declaration names the dataset's cameras, its state and action keys and its instruction, and says what its action
means; the result is an `oxe.Standardization` like the registry's, so the dataset goes through the same reader
checks, statistics, windows and augmentation. It works for LeRobot datasets (keys as `meta/info.json` names them)
and for RLDS datasets outside the registry (paths under `steps`, cameras under `steps/observation`):

    name: my_robot                        # the dataset (RLDS: its directory; LeRobot: its directory's name)
    cameras: {primary: observation.images.front, wrist: observation.images.wrist}   # wrist is optional
    state: observation.state
    action: action
    instruction: task                     # LeRobot: always its task; RLDS: a path such as language_instruction
    action_convention:
      motion: delta                       # delta | absolute (end-effector pose targets)
      rotation: euler                     # euler (roll, pitch, yaw) | axis_angle | quaternion (x, y, z, w)
      gripper_open: 1.0                   # the raw gripper value of a fully open gripper
      gripper_closed: 0.0                 # ... and of a closed one (their order gives the sign)
      # optional, [start, stop) in the action / state vector; the defaults follow xyz, rotation, gripper:
      position: [0, 3]
      orientation: [3, 6]                 # [3, 7] for quaternions
      gripper: 6
      state_position: [0, 3]              # absolute motion only: the reached pose in the state
      state_orientation: [3, 6]

The canonical action is the registry's: xyz delta, roll/pitch/yaw delta (extrinsic x-y-z Euler angles, as
scipy's "xyz"), and the gripper as an absolute command with 1 = open, 0 = closed:
- delta: xyz as given; Euler deltas as given, axis-angle and quaternion deltas converted to Euler angles;
- absolute: xyz target minus the reached xyz of the same step, and the rotation that takes the reached
  orientation to the target one (R_target R_reached^T, in the base frame) as Euler angles;
- gripper: (g - closed) / (open - closed), clipped to [0, 1].
The proprio is the whole state vector. A file (YAML or JSON) holds one declaration or a list of them.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cronus_jax.data import DatasetError, oxe

MOTIONS = ("delta", "absolute")
ROTATIONS = {"euler": 3, "axis_angle": 3, "quaternion": 4}  # representation -> its number of values
TOP_LEVEL = ("name", "cameras", "state", "action", "instruction", "action_convention")
CONVENTION = ("motion", "rotation", "gripper_open", "gripper_closed", "position", "orientation", "gripper",
              "state_position", "state_orientation")
CAMERAS = ("primary", "wrist")
NAME = re.compile(r"^[A-Za-z0-9_.-]+$")  # a mixture entry: no ':' (weights), ',' (entries) or spaces
DEFAULT_INSTRUCTION = "task"  # LeRobot's language field; RLDS declarations name their own path


# ----------------------------------------------------------------------------------------------------
# Rotations (scipy's Rotation: quaternions are scalar-last)


def rotation_from(values: np.ndarray, representation: str) -> Any:
    from scipy.spatial.transform import Rotation

    v = np.asarray(values, np.float64)
    if representation == "euler":
        return Rotation.from_euler("xyz", v)
    if representation == "axis_angle":
        return Rotation.from_rotvec(v)
    return Rotation.from_quat(v)


def euler(rotation: Any) -> np.ndarray:
    """Roll, pitch, yaw (extrinsic x-y-z) of scipy rotations, (T, 3) float32."""
    return rotation.as_euler("xyz").astype(np.float32).reshape(-1, 3)


@dataclasses.dataclass(frozen=True)
class Convention:
    """A declared action convention as the standardisation's transform: fields -> (action (T, 7), proprio (T, P))."""

    state: str
    action: str
    motion: str
    rotation: str
    gripper_open: float
    gripper_closed: float
    position: tuple[int, int]
    orientation: tuple[int, int]
    gripper: int
    state_position: tuple[int, int] | None = None
    state_orientation: tuple[int, int] | None = None

    def gripper_state(self, raw: np.ndarray) -> np.ndarray:
        """Raw gripper values -> 1 = open, 0 = closed."""
        scaled = (np.asarray(raw, np.float64) - self.gripper_closed) / (self.gripper_open - self.gripper_closed)
        return np.clip(scaled, 0.0, 1.0).astype(np.float32)

    def motion_delta(self, action: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(xyz delta (T, 3), roll/pitch/yaw delta (T, 3)) of the action."""
        position = action[:, slice(*self.position)]
        orientation = action[:, slice(*self.orientation)]
        if self.motion == "delta":
            rpy = orientation if self.rotation == "euler" else euler(rotation_from(orientation, self.rotation))
            return position, rpy
        reached = state[:, slice(*self.state_position)]
        turn = rotation_from(orientation, self.rotation) * rotation_from(
            state[:, slice(*self.state_orientation)], self.rotation).inv()
        return position - reached, euler(turn)

    def __call__(self, fields: oxe.Fields) -> tuple[np.ndarray, np.ndarray]:
        action = np.asarray(fields[self.action], np.float32)
        state = np.asarray(fields[self.state], np.float32)
        if len(action) == 0:
            return np.zeros((0, 7), np.float32), state
        xyz, rpy = self.motion_delta(action, state)
        gripper = self.gripper_state(action[:, self.gripper])
        return np.concatenate([xyz, rpy, gripper[:, None]], axis=1).astype(np.float32), state

    @property
    def action_width(self) -> int:
        return max(self.position[1], self.orientation[1], self.gripper + 1)

    @property
    def state_width(self) -> int:
        if self.motion == "delta":
            return 0
        return max(self.state_position[1], self.state_orientation[1])


# ----------------------------------------------------------------------------------------------------
# Parsing


def _fail(where: str, what: str, expected: str) -> DatasetError:
    return DatasetError(f"{where}: {what}; expected {expected}.")


def _text(value: Any, where: str, field: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise _fail(where, f"{field} is {value!r}", "a non-empty text")
    return value.strip()


def _number(value: Any, where: str, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise _fail(where, f"action_convention.{field} is {value!r}", "a finite number")
    return float(value)


def _span(value: Any, where: str, field: str, width: int) -> tuple[int, int]:
    ok = (isinstance(value, (list, tuple)) and len(value) == 2
          and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value))
    if not ok or value[1] - value[0] != width:
        raise _fail(where, f"action_convention.{field} is {value!r}",
                    f"[start, stop) of {width} values, e.g. [0, {width}]")
    return int(value[0]), int(value[1])


def _index(value: Any, where: str, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise _fail(where, f"action_convention.{field} is {value!r}", "an index >= 0 into the action vector")
    return int(value)


def _unknown(mapping: Mapping, allowed: Sequence[str], where: str, section: str) -> None:
    extra = sorted(str(k) for k in mapping if k not in allowed)
    if extra:
        raise _fail(where, f"{section} has the unknown field(s) {extra}", f"only {list(allowed)}")


def convention(mapping: Any, state: str, action: str, where: str) -> Convention:
    """The `action_convention` section -> a Convention, every field checked."""
    if not isinstance(mapping, Mapping):
        raise _fail(where, f"action_convention is {type(mapping).__name__}", "a mapping with motion, rotation, "
                    "gripper_open and gripper_closed")
    _unknown(mapping, CONVENTION, where, "action_convention")
    for field in ("motion", "rotation", "gripper_open", "gripper_closed"):
        if field not in mapping:
            raise _fail(where, f"action_convention has no {field}", f"{field} (docs/data.md)")
    motion, rotation = mapping["motion"], mapping["rotation"]
    if motion not in MOTIONS:
        raise _fail(where, f"action_convention.motion is {motion!r}", f"one of {list(MOTIONS)}")
    if rotation not in ROTATIONS:
        raise _fail(where, f"action_convention.rotation is {rotation!r}", f"one of {list(ROTATIONS)}")
    opened = _number(mapping["gripper_open"], where, "gripper_open")
    closed = _number(mapping["gripper_closed"], where, "gripper_closed")
    if opened == closed:
        raise _fail(where, f"action_convention.gripper_open and gripper_closed are both {opened}",
                    "two different values (the raw values of an open and of a closed gripper)")
    n = ROTATIONS[rotation]
    position = _span(mapping.get("position", [0, 3]), where, "position", 3)
    orientation = _span(mapping.get("orientation", [3, 3 + n]), where, "orientation", n)
    gripper = _index(mapping.get("gripper", 3 + n), where, "gripper")
    state_position = state_orientation = None
    if motion == "absolute":
        state_position = _span(mapping.get("state_position", [0, 3]), where, "state_position", 3)
        state_orientation = _span(mapping.get("state_orientation", [3, 3 + n]), where, "state_orientation", n)
    elif "state_position" in mapping or "state_orientation" in mapping:
        raise _fail(where, "action_convention gives state_position/state_orientation for delta motion",
                    "them only with motion: absolute (the reached pose that absolute targets are relative to)")
    return Convention(state, action, motion, rotation, opened, closed, position, orientation, gripper,
                      state_position, state_orientation)


def canonical(mapping: Mapping[str, Any], conv: Convention) -> dict[str, Any]:
    """The declaration with every default filled in: what the statistics depend on, and what `write` writes."""
    out = {"name": mapping["name"], "cameras": dict(mapping["cameras"]), "state": conv.state,
           "action": conv.action, "instruction": mapping.get("instruction", DEFAULT_INSTRUCTION),
           "action_convention": {"motion": conv.motion, "rotation": conv.rotation,
                                 "gripper_open": conv.gripper_open, "gripper_closed": conv.gripper_closed,
                                 "position": list(conv.position), "orientation": list(conv.orientation),
                                 "gripper": conv.gripper}}
    if conv.motion == "absolute":
        out["action_convention"].update(state_position=list(conv.state_position),
                                        state_orientation=list(conv.state_orientation))
    return out


def standardization(mapping: Any, where: str) -> oxe.Standardization:
    """One declaration (a mapping) -> its Standardization, or a one-sentence DatasetError naming `where` and the
    field."""
    if not isinstance(mapping, Mapping):
        raise _fail(where, f"a declaration is a {type(mapping).__name__}", "a mapping (docs/data.md)")
    _unknown(mapping, TOP_LEVEL, where, "the declaration")
    for field in ("name", "cameras", "state", "action", "action_convention"):
        if field not in mapping:
            raise _fail(where, f"the declaration has no {field}", f"{field} (docs/data.md)")
    name = _text(mapping["name"], where, "name")
    if not NAME.match(name):
        raise _fail(where, f"name is {name!r}", "letters, digits, '_', '-' and '.' only (it is a mixture entry)")
    try:
        oxe.standardization(name)
    except DatasetError:
        pass
    else:
        raise _fail(where, f"name {name!r} is a built-in registry entry", "another name (the built-in entries of "
                    "cronus_jax/data/oxe.py are not redeclared)")
    cameras = mapping["cameras"]
    if not isinstance(cameras, Mapping) or "primary" not in cameras:
        raise _fail(where, f"cameras is {cameras!r}", "a mapping with primary (and optionally wrist) keys")
    _unknown(cameras, CAMERAS, where, "cameras")
    cameras = {camera: _text(key, where, f"cameras.{camera}").removeprefix("observation/")
               for camera, key in cameras.items()}
    state, action = _text(mapping["state"], where, "state"), _text(mapping["action"], where, "action")
    if state == action:
        raise _fail(where, f"state and action are both {state!r}", "two different keys")
    instruction = _text(mapping.get("instruction", DEFAULT_INSTRUCTION), where, "instruction")
    conv = convention(mapping["action_convention"], state, action, where)
    widths = {action: conv.action_width, **({state: conv.state_width} if conv.state_width else {})}
    return oxe.Standardization(
        name=name, layout=oxe.DECLARED_LAYOUT, cameras={"wrist": None, **cameras}, instruction=instruction,
        fields=(state, action), transform=conv, widths=widths,
        declaration=canonical({**mapping, "name": name, "cameras": cameras, "instruction": instruction}, conv))


def read_file(path: str | Path) -> list[oxe.Standardization]:
    """The declarations of one YAML or JSON file (a mapping, or a list of mappings)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise DatasetError(f"declaration file {path} does not exist; expected a YAML or JSON file (docs/data.md).")
    text = path.read_text()
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            content = yaml.safe_load(text)
        elif path.suffix == ".json":
            content = json.loads(text)
        else:
            raise DatasetError(f"declaration file {path} ends in {path.suffix!r}; expected .yaml, .yml or .json.")
    except DatasetError:
        raise
    except Exception as e:  # yaml and json raise their own types; one sentence naming the place is what helps
        raise DatasetError(f"declaration file {path} does not parse ({type(e).__name__}: "
                           f"{str(e).splitlines()[0] if str(e) else ''}); expected YAML or JSON.") from None
    entries = content if isinstance(content, list) else [content]
    return [standardization(entry, f"{path} (declaration {i})" if len(entries) > 1 else str(path))
            for i, entry in enumerate(entries)]


def load(paths: str | Sequence[str]) -> dict[str, oxe.Standardization]:
    """`data.declarations` (comma-separated files, or a sequence of them) -> {name: Standardization}."""
    if isinstance(paths, str):
        paths = [p.strip() for p in paths.split(",") if p.strip()]
    out: dict[str, oxe.Standardization] = {}
    for path in paths:
        for std in read_file(path):
            if std.name in out:
                raise DatasetError(f"declaration file {path} declares {std.name!r} again; expected each dataset "
                                   "declared once across data.declarations.")
            out[std.name] = std
    return out


def write(path: str | Path, declaration: Mapping[str, Any]) -> Path:
    """Write one (canonical) declaration as YAML; returns the path. It is checked by parsing it back first."""
    import yaml

    path = Path(path)
    standardization(declaration, str(path))
    path.write_text(yaml.safe_dump(dict(declaration), sort_keys=False, default_flow_style=None))
    return path
