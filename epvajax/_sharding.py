"""Sharding a batched function over several devices (and several hosts).

A *batched function* takes a pytree whose array leaves share a leading points axis and
returns a pytree whose array leaves have the same leading axis (a ``jax.vmap`` of a
per-point solve is one). :func:`shard_map_batch` runs it over a one-dimensional
``jax.sharding.Mesh`` of ``n_devices`` devices with ``jax.shard_map``: the points axis is
padded to a multiple of ``n_devices`` (by repeating the last point), each device solves its
contiguous block, and the padding is dropped from the result. Because every point is
solved independently, the sharded result equals the single-device one (to the last bit on
CPU, where the devices are the same kind; see ``tests/test_sweep_sharding.py``).

On CPU, more than one device exists only if ``XLA_FLAGS`` contains
``--xla_force_host_platform_device_count=N`` *before* JAX starts.

Multi-host: after ``jax.distributed.initialize(...)`` every process sees all devices in
``jax.devices()`` but can only run on its own ``jax.local_devices()``. The mesh built here
is always made of local devices, so the same code runs unchanged in every process; the
split of the work between processes is the caller's (see :mod:`epvajax.sweeps`, which gives
process ``p`` of ``P`` every chunk ``c`` with ``c % P == p``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from ._errors import EpvaError

#: Name of the mesh axis the points are split over.
AXIS = "points"


def available_devices() -> list:
    """The devices this process can run on (``jax.local_devices()``)."""
    return list(jax.local_devices())


def check_devices(n_devices: int, where: str = "--devices") -> int:
    """Validate a device count against what this process has; return it as an int."""
    if isinstance(n_devices, bool) or not isinstance(n_devices, (int, np.integer)):
        raise EpvaError(f"{where} must be a whole number of devices, got {n_devices!r}")
    n = int(n_devices)
    have = len(available_devices())
    if n < 1:
        raise EpvaError(f"{where} must be >= 1, got {n}")
    if n > have:
        platform = available_devices()[0].platform
        hint = (
            f" (on CPU, start with XLA_FLAGS=--xla_force_host_platform_device_count={n})"
            if platform == "cpu"
            else ""
        )
        raise EpvaError(f"{where} {n}: only {have} {platform} device(s) available{hint}")
    return n


def device_mesh(n_devices: int) -> Mesh:
    """A one-dimensional mesh (axis ``"points"``) of this process's first ``n_devices``."""
    n = check_devices(n_devices)
    return Mesh(np.array(available_devices()[:n]), (AXIS,))


def batch_size(batch) -> int:
    """The common leading-axis length of the array leaves of ``batch``."""
    sizes = {int(np.shape(x)[0]) for x in jax.tree_util.tree_leaves(batch) if np.ndim(x) > 0}
    if len(sizes) != 1:
        raise EpvaError(
            f"batch leaves must share one leading points axis, got lengths {sorted(sizes)}"
        )
    return sizes.pop()


def pad_batch(batch, multiple: int):
    """Pad the leading axis of every leaf to a multiple of ``multiple``.

    The padding repeats the last point, so padded members are valid inputs (they solve
    like the last point and are discarded). Returns ``(padded_batch, n)`` with ``n`` the
    original length.
    """
    n = batch_size(batch)
    pad = (-n) % multiple
    if pad == 0:
        return batch, n

    def _pad(x):
        x = jnp.asarray(x)
        tail = jnp.repeat(x[-1:], pad, axis=0)
        return jnp.concatenate([x, tail], axis=0)

    return jax.tree_util.tree_map(_pad, batch), n


@functools.lru_cache(maxsize=32)
def _sharded_cached(fn, n_devices: int):
    mesh = device_mesh(n_devices)
    # check_vma=False: the batched solves use while loops whose carried values mix
    # per-device and replicated data; every point is independent, so nothing needs the
    # varying-manual-axes check.
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=P(AXIS), out_specs=P(AXIS), check_vma=False)
    return jax.jit(mapped)


def sharded(fn, n_devices: int):
    """``fn`` (a batched function) as a jitted function sharded over ``n_devices``.

    The returned function requires the leading axis to be a multiple of ``n_devices``
    (use :func:`pad_batch`); with ``n_devices == 1`` it is ``jax.jit(fn)``. Cached per
    ``(fn, n_devices)``, so calling it again with new values of the same shapes does not
    recompile.
    """
    n = check_devices(n_devices)
    if n == 1:
        return _jit_cached(fn)
    return _sharded_cached(fn, n)


@functools.lru_cache(maxsize=32)
def _jit_cached(fn):
    return jax.jit(fn)


def shard_map_batch(fn, batch, n_devices: int = 1):
    """Run the batched function ``fn`` on ``batch`` sharded over ``n_devices`` devices.

    **Arguments:**

    - `fn`: a batched function, pytree -> pytree, every array leaf with a leading points
      axis in and out (for example ``jax.vmap(solve_one)``). Pass the same function object
      each time to reuse its compilation.
    - `batch`: the input pytree; the array leaves share their leading length ``n``.
    - `n_devices`: how many of this process's devices to use (``1`` = plain ``jax.jit``).

    **Returns:** ``fn(batch)``, with the leading axis of length ``n`` (padding removed).

    Raises :class:`epvajax.EpvaError` if ``n_devices`` exceeds the devices available.
    """
    n_dev = check_devices(n_devices)
    padded, n = pad_batch(batch, n_dev)
    out = sharded(fn, n_dev)(padded)
    if batch_size(padded) == n:
        return out
    return jax.tree_util.tree_map(lambda x: x[:n] if np.ndim(x) > 0 else x, out)
