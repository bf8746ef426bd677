"""One device mesh with `data` and `fsdp` axes, and the rules that place parameters and batches on it.

The batch is split over every device (both axes). A parameter is split along its largest axis that
`fsdp` divides, if it is large enough to be worth it; the rest are replicated. The same code serves 1
CPU, 8 fake CPU devices, one GPU and many hosts.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from cronus_jax.model.config import ConfigError

BATCH_AXES = ("data", "fsdp")
MIN_SHARDED_SIZE = 2**14  # smaller parameters are replicated: splitting them costs more than it saves


def make_mesh(data: int, fsdp: int, devices=None) -> Mesh:
    """`data=-1` takes every device not used by `fsdp`."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp < 1 or (data != -1 and data < 1):
        raise ConfigError(f"train.mesh data={data}, fsdp={fsdp}: each must be >= 1 (data may be -1 for 'the rest').")
    if data == -1:
        if n % fsdp:
            raise ConfigError(f"train.mesh.fsdp={fsdp} does not divide the {n} devices.")
        data = n // fsdp
    if data * fsdp != n:
        raise ConfigError(f"train.mesh data={data} x fsdp={fsdp} = {data * fsdp} devices, but {n} are present.")
    return Mesh(np.asarray(devices).reshape(data, fsdp), ("data", "fsdp"))


def param_spec(shape: tuple[int, ...], fsdp: int) -> P:
    if fsdp == 1 or math.prod(shape) < MIN_SHARDED_SIZE:
        return P()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % fsdp == 0:
            spec = [None] * len(shape)
            spec[axis] = "fsdp"
            return P(*spec)
    return P()


def state_shardings(mesh: Mesh, abstract_state: Any) -> Any:
    fsdp = mesh.shape["fsdp"]
    return jax.tree_util.tree_map(lambda x: NamedSharding(mesh, param_spec(tuple(x.shape), fsdp)), abstract_state)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXES))


def put_batch(mesh: Mesh, local_batch: Any) -> Any:
    """This process's rows of the global batch -> global arrays split over every device of the mesh."""
    sharding = batch_sharding(mesh)
    return jax.tree_util.tree_map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
                                  local_batch)
