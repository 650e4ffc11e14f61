"""Spreading the realizations of a batch over several devices (SPMD over the leading batch axis).

Every :class:`jamjax.engine.engine.JamState` array leads with the batch axis ``B`` except the two batch-wide
scalars ``overflow`` and ``rebuilds``. :class:`BatchPlacement` builds a one-axis
:class:`jax.sharding.Mesh` (axis name ``"batch"``) over ``d`` devices and ``jax.device_put``s the state
with a :class:`~jax.sharding.NamedSharding` that splits axis 0 of every array of rank >= 1 into ``d``
equal blocks and replicates the rank-0 arrays. The engine's jitted chunk then runs SPMD: each device
integrates its ``B / d`` realizations, and the batch-wide decisions of the step (``jnp.any`` of the
rebuild test, ``jnp.all`` of ``done``, the overflow flag) become cross-device reductions inserted by
the compiler. Nothing in the step itself changes.

Which devices (``Engine(devices=...)``):

* ``None`` (default, "auto"): the local devices of the default backend. The batch goes over the
  largest number ``d`` of them that divides ``B`` (:func:`devices_for_batch`); with one device, or
  when only ``d = 1`` divides ``B``, nothing is placed: the arrays stay where JAX puts them, exactly as
  without this module. On a normal CPU process (one CPU device) and on a one-GPU machine auto
  therefore changes nothing.
* an ``int`` ``k``: the first ``k`` local devices of the default backend; ``k = 1`` places nothing.
* a sequence of :class:`jax.Device`: exactly those (one platform, no repeats).

An explicit choice (``int`` >= 2 or a sequence) refuses a batch that its device count does not divide
(``ValueError``): padding would add fake realizations and ``jam`` would report them. Several CPU
devices exist only when ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` is set before jax is
first imported (:func:`forced_host_env` builds such an environment for a subprocess).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["BATCH_AXIS", "BatchPlacement", "devices_for_batch", "forced_host_env", "spread", "shard_rows"]

BATCH_AXIS = "batch"
_FORCE_FLAG = "--xla_force_host_platform_device_count"

DeviceSpec = None | int | Sequence[Any]


def devices_for_batch(n_available: int, batch: int) -> int:
    """The auto rule: the largest ``d <= n_available`` that divides ``batch`` (1 when none larger does)."""
    if n_available < 1 or batch < 1:
        raise ValueError(f"need n_available >= 1 and batch >= 1, got {n_available} and {batch}")
    return max(d for d in range(1, min(n_available, batch) + 1) if batch % d == 0)


def _hint(platform: str) -> str:
    if platform == "cpu":
        return (
            f" (several CPU devices exist only when XLA_FLAGS={_FORCE_FLAG}=N is set before jax is imported; "
            f"see jamjax.engine.devices.forced_host_env)"
        )
    return ""


class BatchPlacement:
    """Where the realizations of a batch live: validated once, then a mesh per batch size.

    Parameters
    ----------
    devices: ``None`` (auto), an ``int`` count of local devices of the default backend, or a sequence
        of :class:`jax.Device`. See the module docstring for the rule.
    """

    def __init__(self, devices: DeviceSpec = None):
        self.spec = devices
        if devices is None:
            self.devices = tuple(jax.local_devices())
            self.auto = True
        elif isinstance(devices, (bool, np.bool_)):
            raise ValueError(f"devices must be None, a device count or a list of devices, got {devices!r}")
        elif isinstance(devices, (int, np.integer)):
            local = jax.local_devices()
            if devices < 1:
                raise ValueError(f"devices must be >= 1, got {devices}")
            if devices > len(local):
                raise ValueError(
                    f"devices={devices} but only {len(local)} {local[0].platform} device(s) "
                    f"are available{_hint(local[0].platform)}"
                )
            self.devices = tuple(local[: int(devices)])
            self.auto = False
        elif isinstance(devices, (str, bytes)) or not hasattr(devices, "__iter__"):
            raise ValueError(f"devices must be None, a device count or a list of devices, got {devices!r}")
        else:
            devs = tuple(devices)
            if not devs:
                raise ValueError("devices: an empty list of devices")
            if not all(isinstance(d, jax.Device) for d in devs):
                raise ValueError(f"devices: every entry must be a jax.Device, got {devs!r}")
            if len(set(devs)) != len(devs):
                raise ValueError(f"devices: a device is listed twice: {devs!r}")
            if len({d.platform for d in devs}) > 1:
                raise ValueError(f"devices: all devices must share one platform, got {devs!r}")
            self.devices = devs
            self.auto = False
        self._meshes: dict[int, Mesh | None] = {}

    def count(self, batch: int) -> int:
        """How many devices a batch of ``batch`` realizations is spread over (raises if not evenly)."""
        if batch < 1:
            raise ValueError(f"the batch needs >= 1 realization, got {batch}")
        n = len(self.devices)
        if self.auto:
            return devices_for_batch(n, batch)
        if batch % n:
            raise ValueError(
                f"{batch} realizations cannot be split evenly over {n} devices: use a multiple of {n} "
                f"realizations, an explicit device count that divides {batch}, or devices=None "
                f"(auto: the largest device count that divides the batch)"
            )
        return n

    def mesh(self, batch: int) -> Mesh | None:
        """The one-axis mesh for ``batch`` realizations; ``None`` when nothing is to be placed."""
        if batch not in self._meshes:
            d = self.count(batch)
            # an explicit one-device list still places (moves the state there); a count of 1 does not
            place = d > 1 or (not self.auto and not isinstance(self.spec, (int, np.integer)))
            self._meshes[batch] = Mesh(np.array(self.devices[:d]), (BATCH_AXIS,)) if place else None
        return self._meshes[batch]

    def put(self, tree, batch: int):
        """``tree`` with axis 0 of each rank >= 1 array split over the mesh, rank-0 arrays replicated.

        Without a mesh (one device) ``tree`` is returned unchanged, not copied.
        """
        mesh = self.mesh(batch)
        if mesh is None:
            return tree
        split = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
        whole = NamedSharding(mesh, PartitionSpec())

        def one(x):
            if np.ndim(x) == 0:
                return jax.device_put(x, whole)
            if np.shape(x)[0] != batch:
                raise ValueError(f"an array of shape {np.shape(x)} does not lead with the batch axis B={batch}")
            return jax.device_put(x, split)

        return jax.tree_util.tree_map(one, tree)

    def describe(self, batch: int) -> dict:
        """JSON-ready summary: platform, device ids used for ``batch`` and realizations per device."""
        mesh = self.mesh(batch)
        devs = list(mesh.devices.flat) if mesh is not None else [jax.local_devices()[0]]
        return {
            "spec": "auto" if self.auto else repr(self.spec),
            "platform": devs[0].platform,
            "device_ids": [int(d.id) for d in devs],
            "devices": len(devs),
            "realizations_per_device": batch // len(devs),
            "sharded": mesh is not None,
        }


def spread(tree) -> int:
    """The number of distinct devices holding the arrays of ``tree`` (1 for an unsharded state)."""
    devs = set()
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, jax.Array):
            devs |= set(leaf.sharding.device_set)
    return len(devs)


def shard_rows(x: jax.Array) -> dict:
    """``{device id: number of leading-axis rows held there}`` for one array (its addressable shards)."""
    out: dict = {}
    for sh in x.addressable_shards:
        out[int(sh.device.id)] = out.get(int(sh.device.id), 0) + int(sh.data.shape[0])
    return out


def forced_host_env(n: int, env: dict | None = None) -> dict:
    """A copy of ``env`` (default ``os.environ``) whose ``XLA_FLAGS`` force ``n`` CPU host devices.

    For a *subprocess*: the flag only acts if set before jax is first imported. An existing
    ``--xla_force_host_platform_device_count`` is replaced; other flags are kept.
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"the forced host device count must be an integer >= 1, got {n!r}")
    env = dict(os.environ if env is None else env)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(_FORCE_FLAG)]
    env["XLA_FLAGS"] = " ".join(flags + [f"{_FORCE_FLAG}={int(n)}"])
    return env
