"""The one batch runner: many independent simulations as one native batch, sharded over every device.

A study hands this module a *local program* and the arguments of its items (designs x roads, each item one
simulation); the module shards the items over a one-axis :class:`jax.sharding.Mesh` of the devices
(``jax.devices()`` by default, every device of every host), pads them to a multiple of the device count,
calls one compiled program, gathers the results to the host and recomputes the items that diverged.

The local program
    ``local(opts, *per_item, *shared) -> dict`` runs on one device's share of the items. ``per_item`` are
    pytrees whose leaves have a leading item axis (this device's ``b`` items), ``shared`` are pytrees
    replicated on every device (stacked design ``Params``, pre-generated wheel inputs, tables indexed per
    item, a PRNG key), ``opts`` is static and hashable (an :class:`diffsusp.params.Options`, or whatever
    static settings the program takes; ``fallback_opts`` takes its place for the recomputed items). It
    returns a dict of arrays (or pytrees of arrays) with a leading item axis ``(b, ...)``,
    ``"diverged_step"`` (``(b,)``, -1 for a finite run) among them. It typically builds the ``b`` wheel
    inputs (generated from per-item keys, or :func:`take` of a stacked batch), the ``b`` designs
    (:func:`take` of stacked Params, or ``params.replace`` of per-item fields on a base), and calls
    :func:`diffsusp.simulate.simulate` once on them: one native batch, trajectories on the trailing axis of
    the state.

    ``local`` must be hashable by value, since the compiled program is cached on it: a module-level
    function, or a frozen dataclass instance whose fields are its static settings and whose ``__call__``
    is the program (two equal instances share one compilation).

:func:`run` ``(local, per_item, shared, opts, *, fallback_opts=None, batch=None, devices=None) -> dict``
    The results of ``n`` items (``n`` = the leading length of ``per_item``'s leaves, host arrays that every
    process holds whole) as numpy arrays ``(n, ...)``: the dict of ``local`` plus ``"fallback"``
    (``(n,)`` int8, 1 where ``fallback_opts`` gave the numbers). The items are padded to ``batch``
    (default: ``n`` rounded up to a multiple of the device count; the padding repeats the last item and is
    dropped). Items with ``diverged_step >= 0`` are recomputed with ``fallback_opts`` when it is given, in
    one call padded to :func:`fallback_batch` items (a power of two per device, so few shapes compile);
    their ``diverged_step`` is then the fallback's.

:func:`program` ``(local, opts, devices=None) -> Program``
    The compiled pieces, for callers that time or lower the program themselves: ``Program.fn(per_item,
    shared)`` is ``jit(shard_map(local))`` with the per-item tuple split along the item axis and the
    shared tuple replicated (its outputs stay sharded on the devices); ``Program.place(per_item, shared)``
    makes its global arguments from host arrays. Cached per (local, opts, devices); ``jax.jit`` keeps one
    executable per argument shapes.

Several hosts
    Every process calls :func:`run` with the same arguments; each feeds its own devices' share
    (``jax.make_array_from_callback``) and every process gets all the results
    (``multihost_utils.process_allgather``).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "items"


def padded_batch(n: int, n_devices: int) -> int:
    """Items per call: ``n`` rounded up to a multiple of the device count."""
    return -(-n // n_devices) * n_devices


def fallback_batch(n: int, n_devices: int) -> int:
    """Items per fallback call: a power of two per device, so that few distinct shapes are compiled."""
    per_device = -(-n // n_devices)
    return n_devices * (1 << (per_device - 1).bit_length())


def take(tree, index):
    """The rows ``index`` of every leaf of a stacked pytree (per-item designs or roads from stacked ones)."""
    return jax.tree.map(lambda a: a[index], tree)


class Program(NamedTuple):
    fn: Callable  # jit(shard_map(local)): (per_item tuple, shared tuple) -> dict, item axis sharded
    mesh: Mesh
    items: NamedSharding  # the item axis split over the devices: per-item arguments and the outputs
    shared: NamedSharding  # replicated: shared arguments

    @property
    def n_devices(self) -> int:
        return self.mesh.size

    def place(self, per_item: Sequence, shared: Sequence = ()) -> tuple:
        """(per_item, shared) as global arrays on the mesh, from host arrays that every process holds whole."""
        return _global(tuple(per_item), self.items), _global(tuple(shared), self.shared)


def _global(tree, sharding):
    """Global jax.Arrays from host arrays that every process holds whole (works on one or many hosts)."""
    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(one, tree)


@functools.lru_cache(maxsize=32)
def _program(local, opts, devices: tuple) -> Program:
    mesh = Mesh(np.array(devices, dtype=object), (AXIS,))
    items, shared = PartitionSpec(AXIS), PartitionSpec()

    def on_device(per_item, rest):
        return local(opts, *per_item, *rest)

    # check_vma off: the model's scans start from constants (zeros) that the type check would call replicated
    # while their updates vary along the item axis; every item is independent, so nothing is communicated.
    fn = jax.shard_map(on_device, mesh=mesh, in_specs=(items, shared), out_specs=items, check_vma=False)
    items_sh, shared_sh = NamedSharding(mesh, items), NamedSharding(mesh, shared)
    return Program(jax.jit(fn, in_shardings=(items_sh, shared_sh), out_shardings=items_sh), mesh, items_sh,
                   shared_sh)


def program(local: Callable, opts: Any, devices: Optional[Sequence] = None) -> Program:
    """The compiled program of ``local`` for ``opts`` on ``devices`` (default ``jax.devices()``), cached."""
    return _program(local, opts, tuple(jax.devices() if devices is None else devices))


BARRIER_TIMEOUT_S = 3600.0  # the default wait at a chunk for the other hosts, which may still be computing theirs
_barrier = {"timeout_s": BARRIER_TIMEOUT_S, "count": 0}


class HostsTimeout(RuntimeError):
    """Another process did not reach a collective step within the barrier's timeout."""


def set_barrier_timeout(seconds: float) -> None:
    """How long :func:`wait_for_hosts` waits for the other processes (``montecarlo --barrier-timeout``)."""
    _barrier["timeout_s"] = float(seconds)


def wait_for_hosts(what: str) -> None:
    """On several processes, wait until every one reaches this point (before a collective, which would wait
    without end for a process that died or hangs), at most the barrier's timeout; :class:`HostsTimeout` past
    it. Nothing on one process. Every process calls it in the same order (the barrier's name counts them)."""
    if jax.process_count() <= 1:
        return
    from jax._src import distributed  # the coordination client's barrier with a timeout has no public name

    client = getattr(distributed.global_state, "client", None)
    if client is None:
        return
    _barrier["count"] += 1
    timeout_s = _barrier["timeout_s"]
    try:
        client.wait_at_barrier(f"diffsusp-{_barrier['count']}", max(1, int(timeout_s * 1000)))
    except Exception as e:  # JAX's runtime error: DEADLINE_EXCEEDED, or a peer that left
        raise HostsTimeout(f"not every process reached {what} within {timeout_s:g} s "
                           f"({' '.join(str(e).split())[:160]})") from None


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        wait_for_hosts("the end of a chunk")
        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


def _n_items(per_item) -> int:
    leaves = jax.tree.leaves(per_item)
    if not leaves:
        raise ValueError("no per-item argument: the item count is the leading length of the per-item arrays")
    n = len(leaves[0])
    if any(len(a) != n for a in leaves):
        raise ValueError(f"per-item arguments of different lengths: {sorted({len(a) for a in leaves})}")
    return n


def _call(prog: Program, per_item: tuple, shared: tuple, batch: int) -> dict:
    """One call on ``per_item`` padded to ``batch`` items (the last one repeated); the padding is dropped."""
    n = _n_items(per_item)
    if n == 0 or batch < n or batch % prog.n_devices:
        raise ValueError(f"batch {batch} must hold {n} (>= 1) items and be a multiple of {prog.n_devices} devices")
    padded = jax.tree.map(lambda a: np.concatenate([a, np.repeat(a[-1:], batch - n, axis=0)]), per_item)
    out = _to_host(prog.fn(*prog.place(padded, shared)))
    return jax.tree.map(lambda v: np.array(v[:n]), out)


def run(local: Callable, per_item: Sequence, shared: Sequence = (), opts: Any = None, *, fallback_opts: Any = None,
        batch: Optional[int] = None, devices: Optional[Sequence] = None) -> dict:
    """The results of every item, on the host (see the module docstring for the shapes)."""
    per_item = tuple(jax.tree.map(np.asarray, tuple(per_item)))
    shared = tuple(shared)
    prog = program(local, opts, devices)
    n = _n_items(per_item)
    out = _call(prog, per_item, shared, padded_batch(n, prog.n_devices) if batch is None else batch)
    bad = np.flatnonzero(out["diverged_step"] >= 0)
    fallback = np.zeros(n, dtype=np.int8)
    if fallback_opts is not None and bad.size:
        again = _call(program(local, fallback_opts, devices), take(per_item, bad), shared,
                      fallback_batch(bad.size, prog.n_devices))
        for mine, theirs in zip(jax.tree.leaves(out), jax.tree.leaves(again)):
            mine[bad] = theirs
        fallback[bad] = 1
    out["fallback"] = fallback
    return out
