"""Data parallelism over devices and processes: one 1-D mesh with the axis ``"data"``.

Training (:mod:`singref6d_jax.train`), inference (:func:`singref6d_jax.infer`,
:func:`singref6d_jax.encode_reference`) and the evaluation share these helpers:

* :func:`make_mesh` (alias :func:`data_mesh`) builds the mesh from the local devices, or
  from every process's devices after ``jax.distributed.initialize``;
* :func:`shard_batch` turns a batch dict of host arrays into global arrays sharded
  ``P("data")`` (batch axis first); in a multi-process run each process reads only the rows
  of its own devices (:func:`local_rows`), so the other rows of its host arrays may hold
  anything;
* :func:`replicate` places a tree (parameters, a key) on every device of the mesh;
* :func:`to_host` / :func:`gather` copy global arrays back to NumPy (all rows; across
  processes through ``process_allgather``).

A batch handed to ``infer`` as sharded arrays stays sharded through every compiled stage,
and each pair's result is computed from its own row only, so the outputs do not depend on
the number of devices.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from singref6d_jax.devices import parse_devices

__all__ = ["DATA_AXIS", "initialize_distributed", "make_mesh", "data_mesh", "parse_devices", "data_sharding",
           "replicated", "shard_batch", "replicate", "local_rows", "local_data", "from_local",
           "batch_mesh", "to_host", "gather"]

DATA_AXIS = "data"


def initialize_distributed(coordinator_address: str = "", num_processes: int = 0,
                           process_id: int = -1) -> None:
    """``jax.distributed.initialize`` (once per process, before any other JAX call): the
    coordinator ``host:port``, the process count and this process's id; ``""`` / 0 / -1 =
    auto-detected from the cluster environment (SLURM, Open MPI, TPU pods, ...)."""
    jax.distributed.initialize(coordinator_address=coordinator_address or None,
                               num_processes=num_processes or None,
                               process_id=process_id if process_id >= 0 else None)


def make_mesh(num_devices: int = 0, devices: Sequence | None = None) -> Mesh:
    """1-D ``Mesh`` with axis ``"data"`` over ``devices`` (default: all global devices, of
    every process after ``jax.distributed.initialize``), or the first ``num_devices`` of
    them (0 = all; in a multi-process run only all)."""
    devs = list(jax.devices() if devices is None else devices)
    if not isinstance(num_devices, (int, np.integer)) or isinstance(num_devices, bool) \
            or num_devices < 0:
        raise ValueError(f"num_devices: got {num_devices!r}, expected an int >= 0 (0 = all)")
    if num_devices:
        if num_devices > len(devs):
            raise ValueError(f"num_devices: got {num_devices}, expected <= {len(devs)} "
                             "available devices")
        if jax.process_count() > 1 and num_devices != len(devs):
            raise ValueError(f"num_devices: got {num_devices}, expected 0 (all) in a "
                             f"multi-process run ({jax.process_count()} processes)")
        devs = devs[:num_devices]
    return Mesh(np.array(devs), (DATA_AXIS,))


def data_mesh(devices="all") -> Mesh:
    """The mesh of ``devices``: ``"all"`` (every device of every process) or a number
    (the first ``n`` global devices; single-process runs only)."""
    return make_mesh(parse_devices(devices, "devices"))


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Batch axis split over ``"data"``."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of ``mesh``."""
    return NamedSharding(mesh, P())


def _host(x, name: str) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        raise ValueError(f"{name}: got a global array that spans processes, expected host "
                         "data or an array of this process's devices")
    return np.asarray(x)


def _place(x: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array of ``sharding`` whose addressable shards are slices of ``x``."""
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def replicate(tree, mesh: Mesh):
    """``tree``'s array leaves copied to every device of ``mesh`` (leaves already replicated
    on ``mesh`` are kept; ``None`` leaves stay ``None``). In a multi-process run every process
    must pass the same values."""
    sh = replicated(mesh)

    def put(path, x):
        if x is None:
            return None
        if isinstance(x, jax.Array) and x.sharding == sh:
            return x
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(put(path, jax.random.key_data(x)),
                                            impl=jax.random.key_impl(x))
        return _place(_host(x, jax.tree_util.keystr(path) or "tree"), sh)

    return jax.tree_util.tree_map_with_path(put, tree, is_leaf=lambda x: x is None)


def local_rows(mesh: Mesh, batch_size: int) -> list[int]:
    """The rows of a ``batch_size`` batch sharded ``P("data")`` on ``mesh`` that this
    process's devices hold (all rows in a single-process run), ascending."""
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(f"batch_size: got {batch_size}, expected a multiple of the {n} "
                         "devices of the mesh")
    idx = data_sharding(mesh).addressable_devices_indices_map((batch_size,))
    rows = set()
    for (s,) in idx.values():
        rows.update(range(*s.indices(batch_size)))
    return sorted(rows)


def local_data(x: jax.Array) -> np.ndarray:
    """The rows of a ``P("data")``-sharded array that this process holds, ascending (the
    rows :func:`local_rows` names), as one NumPy array."""
    parts = {}
    for shard in x.addressable_shards:
        start = (shard.index[0].start or 0) if shard.index else 0
        if start not in parts:
            parts[start] = np.asarray(shard.data)
    return np.concatenate([parts[k] for k in sorted(parts)], axis=0)


def from_local(local: np.ndarray, mesh: Mesh, batch_size: int) -> jax.Array:
    """Inverse of :func:`local_data`: this process's rows ``local`` (``[len(local_rows),
    ...]``) -> the global ``[batch_size, ...]`` array sharded ``P("data")`` on ``mesh``."""
    rows = local_rows(mesh, batch_size)
    local = np.asarray(local)
    if local.shape[:1] != (len(rows),):
        raise ValueError(f"local: got {local.shape[:1]} rows, expected {len(rows)} (this "
                         f"process's rows of a batch of {batch_size})")
    buf = np.zeros((batch_size,) + local.shape[1:], local.dtype)
    buf[rows] = local
    return _place(buf, data_sharding(mesh))


def shard_batch(batch: Mapping, mesh: Mesh, *,
                replicate_keys: Sequence[str] = ("key", "pair_keys")) -> dict:
    """A batch dict of host arrays (batch axis first, the global batch) -> global arrays
    sharded ``P("data")`` on ``mesh``; ``None`` entries stay ``None`` and the entries named in
    ``replicate_keys`` (the PRNG key) are replicated. The batch size must be a multiple of the
    mesh's devices. In a multi-process run each process reads only its rows of each array
    (:func:`local_rows`)."""
    n = mesh.devices.size
    sh = data_sharding(mesh)
    out = {}
    for k, v in batch.items():
        if v is None:
            out[k] = None
        elif k in replicate_keys:
            out[k] = replicate(v, mesh)
        else:
            x = _host(v, f"batch[{k!r}]")
            if x.ndim == 0 or x.shape[0] % n:
                raise ValueError(f"batch[{k!r}]: got shape {x.shape}, expected a batch axis "
                                 f"that is a multiple of the {n} devices of the mesh")
            out[k] = _place(x, sh)
    return out


def _describe(mesh) -> str:
    return "host data or one device" if mesh is None else \
        f"arrays sharded over a mesh of {mesh.devices.size} devices"


def batch_mesh(batch: Mapping) -> Mesh | None:
    """The mesh of a batch whose arrays are sharded over a ``"data"`` axis (``None`` for host
    arrays or arrays on one device). Raises ``ValueError`` naming the entry when the entries
    disagree (one sharded, another not, or two meshes)."""
    mesh, first = None, None
    for k, v in batch.items():
        if v is None or k in ("key", "pair_keys"):
            continue
        s = getattr(v, "sharding", None)
        m = s.mesh if isinstance(s, NamedSharding) and len(s.device_set) > 1 else None
        if first is None:
            mesh, first = m, k
        elif m != mesh:
            raise ValueError(f"batch[{k!r}]: got {_describe(m)}, expected the sharding of "
                             f"batch[{first!r}] ({_describe(mesh)}): shard every array of "
                             "the batch alike (singref6d_jax.sharding.shard_batch)")
    if mesh is not None and DATA_AXIS not in mesh.axis_names:
        raise ValueError(f"batch[{first!r}]: got a mesh with axes {mesh.axis_names}, expected "
                         f"an axis {DATA_AXIS!r} (singref6d_jax.sharding.make_mesh)")
    return mesh


def to_host(x) -> np.ndarray:
    """NumPy copy of ``x``; a global array spanning processes is gathered (replicated: the
    local copy)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if x.sharding.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def gather(tree: Any):
    """Every array leaf of ``tree`` as a NumPy array of all rows (:func:`to_host`); the
    structure (dicts, named tuples such as ``Matches``) is kept."""
    return jax.tree_util.tree_map(to_host, tree)
