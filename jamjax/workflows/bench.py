"""Library code that the benchmark scripts in ``scripts/`` share, one copy of each piece.

* **Protocols.** :func:`quick_protocol`: the fast protocols that the benchmarks compare, and
  :func:`fast_protocol`, that of a small scene, written as overrides of the
  :class:`~jamjax.engine.Protocol` presets; :func:`timing_protocol`: a compression
  pinned at a constant strain per increment with the jamming stop disabled, for timing a fixed number
  of increments.
* **Timing states.** :func:`compressed_states`: dense, not yet jammed sphere packings at a given
  packing fraction, made reproducibly by the engine's own random insertion and compression (cached
  in a ``.npz`` when asked), and :func:`inserted_states`, the dilute random
  insertions in the same format; :func:`state_of` turns either into an engine state,
  :func:`lammps_state` into the dict the LAMMPS data-file writer takes.
* **Timing.** :class:`TimedRun` (a warm-up that compiles, then timed calls of
  :meth:`Engine.advance <jamjax.engine.Engine.advance>`, interleavable across cases) and
  :func:`time_increments` (one timed call), both giving seconds and microseconds per particle-step.
* **Results files.** :class:`ResultsFile`: a resumable JSON document of keyed records
  (:func:`jamjax.workflows.provenance.load_results` / :func:`~jamjax.workflows.provenance.save_results`),
  each record stamped with :func:`~jamjax.workflows.provenance.machine_info`.
* **Records and text.** :func:`jam_record` (the fields of a :class:`~jamjax.engine.JamResult` the
  benchmarks keep), :func:`mean_std`, :func:`machine_line`, :func:`write_text`, :func:`smoke_folder`.
* **Grain libraries.** :func:`rough_library` (the one-grain regular rough library, built and kept on
  disk) and :func:`smoke_library` (a tiny one carved from a lattice, for smoke runs).

No measured number lives here: the benchmarks' results are in ``docs/reports/``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jamjax.workflows.provenance import load_results, machine_info, save_results

__all__ = [
    "quick_protocol",
    "fast_protocol",
    "timing_protocol",
    "compressed_states",
    "inserted_states",
    "state_of",
    "lammps_state",
    "TimedRun",
    "time_increments",
    "ResultsFile",
    "jam_record",
    "JAM_KEYS",
    "mean_std",
    "certified",
    "machine_line",
    "machines_line",
    "write_text",
    "smoke_folder",
    "rough_library",
    "smoke_library",
]


# ----------------------------------------------------------------------------------------------
# protocols
# ----------------------------------------------------------------------------------------------
def quick_protocol(case: str = "spheres"):
    """The benchmarks' fast protocols, as overrides of the presets.

    * ``"spheres"``: :meth:`Protocol.default` from a denser start (phi_init 0.3) with a lower KE stop
      (1e-20): the engine's earlier default, kept so that the quick benchmarks stay comparable with
      their stored results;
    * ``"grains"``: :meth:`Protocol.default_grains` at a 10x faster strain cap (1e-4), KE stop 1e-18
      and a budget of 300,000 increments.
    """
    from jamjax.engine import Protocol

    if case == "spheres":
        return Protocol.default(phi_init=0.3, ke_per_mass=1e-20)
    if case == "grains":
        return Protocol.default_grains(rate=1e-4, ke_per_mass=1e-18, max_steps=300_000)
    raise ValueError(f"case must be 'spheres' or 'grains', got {case!r}")


def fast_protocol(**overrides):
    """The fast protocol of the test suite's small scene (64 frictional spheres): :meth:`Protocol.default`
    from phi 0.3 at 5e-4 strain per increment, a controller gain of 3e-5 above the automatic one and a
    KE stop of 1e-14; ``overrides`` replace any field."""
    from jamjax.engine import Protocol

    return Protocol.default(**{"phi_init": 0.3, "rate": 5e-4, "gain": 3e-5, "ke_per_mass": 1e-14, **overrides})


def timing_protocol(rate: float = 1e-6, dtype: str = "float64"):
    """:meth:`Protocol.default` with the box shrinking by ``rate`` per increment on every axis while p < p*.

    ``band = 1e-9``: no lane is ever held still, so none stops (and freezes) while timed;
    ``gain = 1e3``: below the target the controller sits at the cap, a constant strain per increment as
    LAMMPS's ``fix deform``. Neither changes the time step or the work of an increment. The KE stop,
    never reached, is raised to what float32 resolves when ``dtype`` is float32.
    """
    from jamjax.engine import FLOAT32_KE_FLOOR, Protocol

    ke = Protocol.default().ke_per_mass
    return Protocol.default(
        rate=rate, band=1e-9, gain=1e3, ke_per_mass=max(ke, FLOAT32_KE_FLOOR) if dtype == "float32" else ke
    )


# ----------------------------------------------------------------------------------------------
# dense timing states
# ----------------------------------------------------------------------------------------------
def compressed_states(
    system,
    phi: float,
    realizations: int = 1,
    seed: int = 0,
    *,
    phi_init: float = 0.3,
    rate: float = 5e-5,
    p_stop: float = 0.5,
    check_every: int = 500,
    max_increments: int = 200_000,
    kernel: str = "auto",
    cache: Path | None = None,
    progress: bool = False,
) -> dict:
    """``realizations`` dense, not yet jammed sphere packings of ``system``, compressed to packing fraction ``phi``.

    The engine inserts ``realizations`` random packings at ``phi_init`` (seeds ``[seed, r]``, as
    ``Engine.init``) and compresses them together under :meth:`Protocol.default` at a strain cap of
    ``rate`` per increment, always in float64, until every box has reached ``phi`` or, first, one
    packing's mean pressure has reached ``p_stop`` times the target (so that none is near jamming and a
    timing protocol below the target keeps compressing them); checked every ``check_every`` increments.
    ``info`` says which came first.

    Returns numpy arrays ``positions`` (absolute, ``(B, N, 3)``), ``velocities``, ``angular_velocities``
    (zeros without rotation) and ``box`` ``(B, 3)``, and an ``info`` dict (increments, seconds, phi,
    contacts per particle and mean p/E per packing, the stop). With ``cache`` (a ``.npz`` path) the
    packings are kept there and reused when every parameter matches.
    """
    from jamjax.engine import Engine, Protocol

    if not 0 < phi_init < phi < 0.74:
        raise ValueError(f"need 0 < phi_init ({phi_init}) < phi ({phi}) < 0.74")
    protocol = Protocol.default(phi_init=phi_init, rate=rate)
    meta = json.dumps(
        dict(
            system=dataclasses.asdict(system.replace(dtype="float64")),
            protocol=dataclasses.asdict(protocol),
            phi=phi,
            p_stop=p_stop,
            realizations=realizations,
            seed=seed,
            check_every=check_every,
        ),
        sort_keys=True,
    )
    if cache is not None and Path(cache).is_file():
        with np.load(cache) as z:
            if str(z["meta"]) == meta:
                return {k: z[k] for k in _ARRAYS} | {"info": json.loads(str(z["info"]))}
    eng = Engine(system.replace(dtype="float64"), protocol, chunk=check_every, devices=1, kernel=kernel)
    t0 = time.perf_counter()
    st = eng.init(realizations, seed=seed)
    k = reallocs = 0
    while True:
        phis = eng.phi(st)
        p_rel = float(np.max(np.mean(np.asarray(st.pressure, np.float64), axis=1))) / protocol.p_target
        stop = "phi" if float(np.min(phis)) >= phi else "pressure" if p_rel >= p_stop else None
        if stop:
            break
        if k >= max_increments:
            raise RuntimeError(f"compressed states: phi {phi} not reached within {max_increments:,} increments")
        st, ran, re = eng.advance(st, check_every)
        k, reallocs = k + ran, reallocs + re
        if progress:
            print(
                f"  compressing: {k:,} increments, phi {float(np.min(phis)):.4f} -> {phi}, p/p* {p_rel:.2f}", flush=True
            )
    box = np.asarray(st.box, np.float64)
    dof = st.dof
    s = np.asarray(dof.s, np.float64)
    out = {
        "positions": s * box[:, None, :],
        "velocities": np.asarray(dof.v, np.float64),
        "angular_velocities": np.zeros_like(s) if dof.w is None else np.asarray(dof.w, np.float64),
        "box": box,
    }
    info = {
        "stop": f"phi >= {phi}" if stop == "phi" else f"p/p* >= {p_stop}",
        "increments": int(k),
        "reallocations": int(reallocs),
        "prep_s": time.perf_counter() - t0,
        "phi": phis.tolist(),
        "contacts_per_particle": [2.0 * int(c) / system.n for c in np.asarray(st.contacts)],
        "p_over_E": np.mean(np.asarray(st.pressure, np.float64), axis=1).tolist(),
    }
    if cache is not None:
        from jamjax._io import atomic_open

        with atomic_open(cache, "wb") as fh:
            np.savez(fh, meta=np.array(meta), info=np.array(json.dumps(info)), **out)
    return out | {"info": info}


_ARRAYS = ("positions", "velocities", "angular_velocities", "box")


def inserted_states(system, phi_init: float, realizations: int = 1, seed: int = 0) -> dict:
    """The engine's random dilute insertions of ``system`` at ``phi_init`` (realization ``r`` from seed
    ``[seed, r]``, as ``Engine.init`` places them), at rest, in the format of :func:`compressed_states`."""
    from jamjax.engine import SphereModel

    model = SphereModel(system.replace(dtype="float64"))
    placed = [model.insert(r, seed, phi_init) for r in range(realizations)]
    box = np.stack([np.asarray(b, np.float64) for _, b in placed])
    s = np.stack([np.asarray(d.s, np.float64) for d, _ in placed])
    z = np.zeros_like(s)
    info = {"phi": [system.solid_volume / float(np.prod(b)) for b in box], "increments": 0}
    return {"positions": s * box[:, None, :], "velocities": z, "angular_velocities": z, "box": box, "info": info}


def state_of(eng, states: dict, lanes: Sequence[int]):
    """An engine state (``eng.state_from_arrays``) of the packings ``lanes`` of :func:`compressed_states`
    (an index may repeat: ``[0, 0, 0, 0]`` is four copies of packing 0), at rest in their compressed motion."""
    lanes = list(lanes)
    return eng.state_from_arrays(
        states["positions"][lanes],
        states["box"][lanes],
        velocities=states["velocities"][lanes],
        angular_velocities=states["angular_velocities"][lanes],
    )


def lammps_state(states: dict, lane: int = 0) -> dict:
    """Packing ``lane`` as :func:`jamjax.lammps.run.write_sphere_data` takes it: ``s`` (fractional), ``v``,
    ``w`` and ``box``."""
    box = states["box"][lane]
    return {
        "s": states["positions"][lane] / box,
        "v": states["velocities"][lane],
        "w": states["angular_velocities"][lane],
        "box": box,
    }


# ----------------------------------------------------------------------------------------------
# timing
# ----------------------------------------------------------------------------------------------
class TimedRun:
    """A state advanced by ``Engine.advance``: ``warmup`` untimed increments (they compile the chunk),
    then timed calls of ``steps`` increments each.

    The cases of a benchmark can be timed in interleaved rounds (one :meth:`timed` call of each case per
    round), so that the load of a shared machine, which comes and goes, falls on all of them alike;
    :meth:`record` keeps the fastest call. A call runs in one compiled chunk when the engine's ``chunk``
    is at least ``steps``. A call that had to reallocate the neighbour list (an overflow: the chunk is
    replayed, and maybe recompiled) is refused, since its time is not that of the increments.
    """

    def __init__(self, eng, st, warmup: int):
        import jax

        self.eng = eng
        t0 = time.perf_counter()
        st, ran, re = eng.advance(st, int(warmup))
        jax.block_until_ready(st)
        self.compile_s = time.perf_counter() - t0
        self._check(ran, warmup, re)
        self.st = st
        self.steps: int | None = None
        self.walls: list[float] = []
        self.rebuilds: list[int] = []
        self.loads: list[float | None] = []

    @staticmethod
    def _check(ran: int, want: int, reallocs: int) -> None:
        if ran != want or reallocs:
            raise RuntimeError(
                f"timing run invalid: {ran} of {want} increments ran, {reallocs} neighbour-list reallocations"
            )

    def timed(self, steps: int) -> float:
        """Advance by ``steps`` increments, timed (blocking); returns the wall time in seconds."""
        import jax

        if self.steps is not None and steps != self.steps:
            raise ValueError(f"every timed call of a TimedRun runs the same steps ({self.steps}), got {steps}")
        self.steps = int(steps)
        r0 = int(self.st.rebuilds)
        t0 = time.perf_counter()
        st, ran, re = self.eng.advance(self.st, self.steps)
        jax.block_until_ready(st)
        wall = time.perf_counter() - t0
        self._check(ran, self.steps, re)
        self.walls.append(wall)
        self.loads.append(_load())
        self.rebuilds.append(int(st.rebuilds) - r0)
        self.st = st
        return wall

    @property
    def lanes(self) -> int:
        return int(self.st.box.shape[0])

    def record(self) -> dict:
        """The fastest call: wall, µs per particle-step per lane (wall / (steps x contact spheres x lanes)),
        rebuilds, and every call's wall, rebuilds and 1-min load."""
        if not self.walls:
            raise RuntimeError("no timed call yet")
        wall = min(self.walls)
        i = self.walls.index(wall)
        B = self.lanes
        return {
            "B": B,
            "steps": self.steps,
            "wall_s": wall,
            "walls_s": list(self.walls),
            "warmup_incl_compile_s": self.compile_s,
            "rebuilds": self.rebuilds[i],
            "rebuilds_all": list(self.rebuilds),
            "loads_1min": list(self.loads),
            "neighbor_capacity": int(self.st.nbrs.idx.shape[-1]),
            "us_per_particle_step": 1e6 * wall / (self.steps * self.eng.model.n_contact * B),
        }


def time_increments(eng, st, steps: int, warmup: int) -> tuple[Any, dict]:
    """``(state, record)``: ``warmup`` untimed increments, then ``steps`` timed ones (:class:`TimedRun`)."""
    run = TimedRun(eng, st, warmup)
    run.timed(steps)
    return run.st, run.record()


def _load() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


# ----------------------------------------------------------------------------------------------
# results files
# ----------------------------------------------------------------------------------------------
class ResultsFile:
    """A resumable results document ``{"protocol": ..., "records": [...]}`` of records keyed by ``"key"``.

    Opening refuses a file written under another ``protocol`` (unless ``fresh``, which starts over); every
    :meth:`add` stamps the record with :func:`machine_info` and rewrites the file atomically, so an
    interrupted benchmark loses at most the case it was running and a rerun skips what is stored.
    Other top-level entries of :attr:`doc` are kept and saved with it; ``"partial"`` (a dict of the
    progress of records under way, keyed like the records) loses an entry once that record is stored.

    Several processes may fill one file (e.g. one per core, each given other cases): every save takes
    the file's lock, reads what the others stored since, and keeps their records beside its own (its own
    win on a shared key; a record any of them discarded stays discarded).
    """

    def __init__(self, path: Path, protocol: dict, fresh: bool = False):
        self.path = Path(path)
        self.protocol = json.loads(json.dumps(protocol))
        self.doc = load_results(self.path, self.protocol, fresh)
        self._mine: set[str] = set()  # keys this object added
        self._dropped: set[str] = set()  # keys this object discarded
        if fresh:  # starting over drops what the file held
            try:
                self._dropped = {r.get("key") for r in json.loads(self.path.read_text()).get("records", [])}
            except (FileNotFoundError, json.JSONDecodeError, AttributeError):
                pass

    @property
    def records(self) -> list[dict]:
        return self.doc["records"]

    def get(self, key: str) -> dict | None:
        return next((r for r in self.records if r.get("key") == key), None)

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None

    def add(self, key: str, rec: dict) -> dict:
        """Store ``rec`` under ``key`` (replacing a stored one), with the machine, and save."""
        rec = {"key": key, **rec, "machine": machine_info()}
        self.doc["records"] = [r for r in self.records if r.get("key") != key] + [rec]
        self._mine.add(key)
        self._dropped.discard(key)
        self.save()
        return rec

    def discard(self, keep: Callable[[dict], bool]) -> None:
        """Drop every record for which ``keep(record)`` is false (not saved until the next :meth:`add`)."""
        self._dropped |= {r.get("key") for r in self.records if not keep(r)}
        self.doc["records"] = [r for r in self.records if keep(r)]

    def save(self) -> None:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        folder = os.open(self.path.parent, os.O_RDONLY)  # the folder is the lock: no lock file left behind
        try:
            fcntl.flock(folder, fcntl.LOCK_EX)
            self._merge_from_disk()  # lock + merge: a record another process saved in between is kept
            save_results(self.path, self.doc)
        finally:
            os.close(folder)  # releases the lock

    def _merge_from_disk(self) -> None:
        """Take in the records another process saved to this file since it was read."""
        try:
            disk = json.loads(self.path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return
        if disk.get("protocol") != self.protocol:
            return  # another protocol's file (``fresh`` overwrites it)
        # the file's records (another process's included; one this object only read and no longer finds
        # there was discarded by the other), then this object's own
        merged = {r.get("key"): r for r in disk.get("records", []) if r.get("key") not in self._dropped}
        merged.update({r.get("key"): r for r in self.records if r.get("key") in self._mine})
        self.doc["records"] = list(merged.values())
        # "partial": progress of records under way, keyed like them; an entry goes once its record is stored
        if isinstance(disk.get("partial"), dict) or isinstance(self.doc.get("partial"), dict):
            partial = {**(disk.get("partial") or {}), **(self.doc.get("partial") or {})}
            self.doc["partial"] = {k: v for k, v in partial.items() if k not in merged}


# ----------------------------------------------------------------------------------------------
# records and text
# ----------------------------------------------------------------------------------------------
#: The fields of ``JamResult.to_dict()`` the benchmarks keep (grain fields only where present).
JAM_KEYS = (
    "phi_J", "phi_J_mean", "phi_J_std", "steps", "wall_s", "converged", "reason", "contacts_per_particle",
    "pressure_over_E", "ke_per_mass", "rebuilds", "reallocations", "us_per_particle_step", "steps_per_s",
    "realizations", "kernel", "subparticles", "exposed_subparticles", "contact_slots", "phi_G", "grains",
    "stable", "certified_fraction", "z", "z_iso", "n_rattlers",
)  # fmt: skip


def jam_record(res) -> dict:
    """A benchmark record of a :class:`~jamjax.engine.JamResult`: :data:`JAM_KEYS`, and the time step."""
    d = res.to_dict()
    rec = {k: d[k] for k in JAM_KEYS if k in d}
    rec["dt"] = d["engine"]["dt"]
    return rec


def certified(rec: dict) -> str:
    """The table cell "k/R": realizations certified stable (``stable``, the certificate every jam result
    carries) out of all; "–" for a record made without the certificate."""
    st = rec.get("stable")
    if not st:
        return "–"
    return f"{sum(1 for s in st if s is True)}/{len(st)}"


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    v = np.asarray(values, float)
    return float(np.mean(v)), float(np.std(v, ddof=1)) if v.size > 1 else 0.0


def queue_makespan(durations: Sequence[float], workers: int) -> float:
    """When the last of ``durations`` (jobs in queue order) ends on ``workers`` workers that each take the
    next job as their last one ends (the shared queue of :func:`jamjax.engine.parallel.run_parallel`),
    with no other cost. ``sum(durations) / workers`` is reached only when the jobs happen to even out."""
    import heapq

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    free = [0.0] * int(workers)
    end = 0.0
    for d in durations:
        t = heapq.heappop(free) + float(d)
        end = max(end, t)
        heapq.heappush(free, t)
    return end


def machine_line(m: dict) -> str:
    """One line naming where a record was measured: date, CPU, cores, 1-min load, jax and its backend."""
    load = m.get("load_avg_1min")
    return (
        f"{str(m.get('date', '?'))[:10]}, {m.get('cpu_model', '?')}, {m.get('cores', '?')} cores"
        f"{f' (load {load:.1f})' if isinstance(load, (int, float)) else ''}, jax {m.get('jax_version', '?')} "
        f"({m.get('jax_backend', '?')}), engine {m.get('engine_commit', '?')}"
    )


def machines_line(machines: Sequence[dict]) -> str:
    """One line for the machines of many records: each distinct machine once (date, CPU, cores, jax),
    the range of the 1-minute load at the records' ends and the engine commits; "" for none."""
    if not machines:
        return ""
    bare = [{k: v for k, v in m.items() if k not in ("load_avg_1min", "engine_commit")} for m in machines]
    where = sorted({machine_line(b).rsplit(", engine", 1)[0] for b in bare})
    loads = [m["load_avg_1min"] for m in machines if isinstance(m.get("load_avg_1min"), (int, float))]
    load = f"; 1-minute load {min(loads):.1f}-{max(loads):.1f} at the records' ends" if loads else ""
    commits = sorted({str(m.get("engine_commit")) for m in machines})
    return f"{'; '.join(where)}{load}; jamjax commits {', '.join(commits)}"


def smoke_folder(out: str | os.PathLike | None, name: str) -> Path:
    """Where a ``--smoke`` run writes its files: beside ``out`` when one was given, else a new temp folder."""
    if out is not None:
        return Path(out).parent
    import tempfile

    return Path(tempfile.mkdtemp(prefix=f"{name}_smoke_"))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically (a kill never leaves it half-written); the folder is created."""
    from jamjax._io import write_atomic

    return write_atomic(path, text)


# ----------------------------------------------------------------------------------------------
# grain libraries
# ----------------------------------------------------------------------------------------------
def rough_library(path: Path, d_sp: float = 0.2, packing=None, progress: bool = False):
    """The one-grain regular rough library (a sphere envelope of diameter ``1/d_sp``, seed 0) at ``path``,
    built with :func:`jamjax.grains.build_library` and saved there when missing: from ``packing`` when
    given (a :class:`~jamjax.grains.Packing`, or a function returning one, called only to build), else
    from the cached subparticle packing of the default size."""
    from jamjax.grains import GrainLibrary, build_library

    path = Path(path)
    if path.is_file():
        return GrainLibrary.load(path)
    print(f"building the grain library {path} (regular rough sphere, d_sp {d_sp:g}) ...", flush=True)
    packing = packing() if callable(packing) else packing
    lib = build_library(1, "sphere", d_sp=d_sp, surface="rough", seed=0, packing=packing, progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    lib.save(path)
    return lib


def smoke_library(d_sp: float = 0.2):
    """A one-grain rough library carved from a jittered fcc lattice (no engine run): for smoke runs only,
    its grain is not the paper's."""
    from jamjax.grains import GrainLibrary, build_grain, lattice_packing

    pk = lattice_packing(cells=6, kind="fcc", jitter=0.05, seed=0)
    return GrainLibrary([build_grain("sphere", d_sp=d_sp, surface="rough", packing=pk, centre=pk.box / 2)])
