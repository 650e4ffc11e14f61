"""Batch efficiency (issue 7, "Accuracy vs time", item 4): what B realizations cost in one vmapped call
against B serial runs, where one step's time goes, and B realizations spread over several devices.

Scene: N = 1000 Hertz-history spheres, mu = 0.2 (as scripts/bench_vs_lammps.py). Parts (``--parts``):

* ``batch``: ``max(--batches)`` distinct compressed states: random insertions at phi 0.25 compressed
  together at ``--prep-rate`` (1e-4) strain per increment to phi ``--prep-phi`` (0.56), kept in
  ``out/batch_efficiency_states.npz`` and reused when the parameters match. From them, ``--steps``
  timed increments at a constant 1e-6 strain per increment with the stop disabled (``band = 1e-9``,
  ``gain = 1e3``, as bench_vs_lammps): B = 1, 5, 10 realizations in one vmapped call, and the same 10
  realizations one at a time. Every run carries the neighbour capacity of the 10-realization batch
  (one ``Engine.init`` sliced), so the work per pair slot is the same and only the batching differs.
  One compiled chunk per B, compile timed apart (a warm-up call). All cases are timed in
  ``--repeats`` interleaved rounds, the fastest call of each kept, so that a shared machine's load
  falls on all of them alike. Reported: µs per particle-step per realization, and the speedup
  = (sum of the B serial walls) / (batched wall).
* ``jam``: a full jam of a small scene (n = 64, mu = 0.2, the test suite's fast scene) for the same
  realizations batched (``Engine.run(B)``) and serially (a fresh ``Engine`` per realization, as B calls
  of ``jam`` would), compile included: what a user waits for. A batch runs until its slowest member has
  jammed and rebuilds when any member needs to, so also its phi_J may differ from the serial run's at
  round-off level; the largest difference is reported.
* ``profile``: one step of the compressed states split into pieces, each jitted on its own and timed
  over ``--reps`` interleaved calls (median): integration (half kicks, drift, contact positions,
  kinetic energy), the rebuild test, the neighbour-list update, the history remap, ``contact_forces``,
  and the rest of the measurement (drag, virial, pressure); the remainder is the whole step, called
  alone without a rebuild, minus those pieces. Update and remap run only at a rebuild: their per-step
  cost is weighted by the rebuild rate measured in part ``batch``. Pieces called alone lose the fusion
  across piece boundaries and pay a per-call cost, so they need not add up to the step inside the
  compiled chunk; the table shows both.
* ``devices`` (only with ``--devices N``): this script again, in a child process with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (or in this process where N devices already
  exist, e.g. GPUs), timing B = N and the batches of ``--batches`` that N divides, on 1 device and
  spread over N (``jamjax.engine.devices.BatchPlacement(N)``, what ``Engine(devices=N)`` uses), and checking
  that both give the same positions.

Results: ``out/batch_efficiency.json`` (``{"protocol", "records"}``, each record with the machine, the
date and the 1-min load), written after each case (timed parts: after each interleaved round); a rerun
skips the cases already there (``--redo PART`` re-measures a part, ``--fresh`` starts over). Markdown
tables are printed at the end.

Usage::

    nice -n 10 .venv/bin/python scripts/batch_efficiency.py --devices 2   # ~15 min on 2 cores at load 6
    ... --parts batch profile --steps 300 --batches 1 5 10 --reps 10
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("batch", "jam", "profile", "devices")
RATE = 1e-6  # strain per increment while timing


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--mu", type=float, default=0.2)
    p.add_argument("--steps", type=int, default=300, help="timed increments per measurement")
    p.add_argument("--warmup", type=int, default=20, help="untimed increments first (compiles)")
    p.add_argument("--repeats", type=int, default=2, help="timed measurements per case (the fastest is kept)")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 5, 10])
    p.add_argument("--prep-rate", type=float, default=1e-4, help="strain/increment making the compressed states")
    p.add_argument("--prep-phi", type=float, default=0.56, help="packing fraction of the compressed states")
    p.add_argument("--reps", type=int, default=30, help="calls per profiled piece")
    p.add_argument("--profile-batches", type=int, nargs="+", default=[1, 5, 10])
    p.add_argument("--jam-n", type=int, default=64, help="particles of the full-jam scene")
    p.add_argument("--jam-max-steps", type=int, default=60000, help="step budget of the full-jam scene")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=["batch", "jam", "profile", "devices"])
    p.add_argument("--devices", type=int, default=None, help="also time B realizations over N devices")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kernel", choices=("native", "jax"), default="native", help="pair kernel (Engine(kernel=...))")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="results (default out/batch_efficiency_native.json; out/batch_efficiency.json with --kernel jax)",
    )
    p.add_argument("--fresh", action="store_true", help="discard stored records")
    p.add_argument("--redo", nargs="+", choices=PARTS, default=[], help="discard the stored records of these parts")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.out is None:
        a.out = ROOT / "out" / ("batch_efficiency.json" if a.kernel == "jax" else f"batch_efficiency_{a.kernel}.json")
    if a.n < 2 or a.jam_n < 2 or a.jam_max_steps < 1 or a.steps < 1 or a.warmup < 1 or a.repeats < 1 or a.reps < 1:
        p.error("--n, --jam-n >= 2 and --steps, --warmup, --repeats, --reps, --jam-max-steps >= 1 are required")
    if any(b < 1 for b in a.batches + a.profile_batches):
        p.error("batch sizes must be >= 1")
    if "profile" in a.parts and max(a.profile_batches) > max(a.batches):
        p.error("--profile-batches may not exceed the largest of --batches (the compressed states made)")
    if not (math.isfinite(a.mu) and a.mu >= 0):
        p.error(f"--mu must be finite and >= 0, got {a.mu}")
    if not (0 < a.prep_rate <= 1e-2):
        p.error("--prep-rate must be in (0, 1e-2]")
    if not (0.25 < a.prep_phi < 0.64):
        p.error("--prep-phi must be in (0.25, 0.64)")
    if a.devices is not None and a.devices < 2:
        p.error("--devices N needs N >= 2")
    if "devices" in a.parts and a.devices is None:
        a.parts = [x for x in a.parts if x != "devices"]
    return a


def protocol(a) -> dict:
    return {
        "n": a.n,
        "mu": a.mu,
        "steps": a.steps,
        "warmup": a.warmup,
        "repeats": a.repeats,
        "batches": sorted(a.batches),
        "prep_rate": a.prep_rate,
        "prep_phi": a.prep_phi,
        "rate": RATE,
        "reps": a.reps,
        "jam_n": a.jam_n,
        "jam_max_steps": a.jam_max_steps,
        "seed": a.seed,
        "kernel": a.kernel,
    }


# ----------------------------------------------------------------------------------------------
# scenes, compressed states
# ----------------------------------------------------------------------------------------------
def timing_scene(a):
    from jamjax.engine.config import Scene

    # band=1e-9: no realization is ever held or stops while timed; gain=1e3: below p* the controller
    # sits at the rate cap, a constant 1e-6 strain per increment (as bench_vs_lammps)
    return Scene(n=a.n, mu=a.mu, phi_init=0.3, rate=RATE, band=1e-9, gain=1e3, seed=a.seed)


def jam_scene(a):
    from jamjax.engine.config import Scene

    return Scene(
        n=a.jam_n,
        mu=0.2,
        phi_init=0.3,
        rate=5e-4,
        ke_per_mass=1e-14,
        gain=3e-5,
        max_steps=a.jam_max_steps,
        seed=a.seed + 1,
    )


def compressed_states(a, log) -> dict:
    """``max(batches)`` distinct compressed states (numpy), made once and kept beside the results.

    Random insertions at phi 0.25 compressed together at ``--prep-rate`` strain per increment until
    every box reaches ``--prep-phi``. The preparing scene's target pressure is 1e-3 so that the
    controller never slows the compression (a p* of 1e-5 would hold a fast compression near phi 0.46,
    where the collisional pressure already reaches it).
    """
    import jax.numpy as jnp
    import numpy as np
    from rich.progress import Progress

    from jamjax.engine.config import Scene
    from jamjax.engine.engine import Engine

    B = max(a.batches)
    path = a.out.with_name(a.out.stem + "_states.npz")
    meta = json.dumps({"n": a.n, "mu": a.mu, "B": B, "prep_rate": a.prep_rate, "prep_phi": a.prep_phi, "seed": a.seed})
    if path.exists() and not a.fresh:
        z = np.load(path)
        if str(z["meta"]) == meta:
            return {k: z[k] for k in z.files if k != "meta"} | {"info": json.loads(str(z["info"]))}
    sc = Scene(n=a.n, mu=a.mu, phi_init=0.25, rate=a.prep_rate, p_target=1e-3, band=1e-9, gain=1e3, seed=a.seed)
    eng = Engine(sc, chunk=250, devices=1, kernel=a.kernel)
    t0 = time.perf_counter()
    st = eng.init(B)
    phi = lambda s: eng.model.solid_volume() / np.prod(np.asarray(s.box), axis=1)  # noqa: E731
    k = 0
    with Progress(transient=True) as prog:
        task = prog.add_task(f"compressed states ({B} realizations, n={a.n}) to phi {a.prep_phi}", total=a.prep_phi)
        while float(np.min(phi(st))) < a.prep_phi:
            new, kk = eng._chunk_fn(st, jnp.asarray(k, jnp.int32), jnp.asarray(250, jnp.int32))
            if bool(new.overflow):
                raise RuntimeError("neighbour list overflowed while preparing the compressed states")
            st, k = new, int(kk)
            prog.update(task, completed=float(np.min(phi(st))))
            if k > 100_000:
                raise RuntimeError(f"compressed states: phi {a.prep_phi} not reached within 100,000 increments")
    info = {
        "steps": k,
        "prep_s": time.perf_counter() - t0,
        "phi": phi(st).tolist(),
        "z": [2.0 * int(c) / a.n for c in np.asarray(st.contacts)],
        "p_over_E": np.mean(np.asarray(st.pressure), axis=1).tolist(),
    }
    out = {
        "s": np.asarray(st.dof.s),
        "v": np.asarray(st.dof.v),
        "w": np.asarray(st.dof.w) if st.dof.w is not None else np.zeros((B, a.n, 3)),
        "box": np.asarray(st.box),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, meta=meta, info=json.dumps(info), **out)
    log(
        f"compressed states: {k} increments, {info['prep_s']:.0f} s, phi {min(info['phi']):.3f}, "
        f"z {np.mean(info['z']):.2f}, p/E {np.mean(info['p_over_E']):.2e}"
    )
    return out | {"info": info}


def full_state(eng, states):
    """``Engine.init`` of all compressed states at once (their common, largest neighbour capacity)."""
    import jax.numpy as jnp
    import numpy as np

    from jamjax.engine.engine import SphereDof

    dt = eng.dtype
    dof = SphereDof(
        jnp.asarray(states["s"], dt),
        jnp.asarray(states["v"], dt),
        jnp.asarray(states["w"], dt) if eng.model.rotation else None,
    )
    return eng.init(len(states["box"]), dof_batch=dof, box_batch=np.asarray(states["box"]))


def take(st, lo, hi):
    """Realizations ``lo:hi`` of a state (rank-0 batch-wide scalars kept)."""
    import jax

    return jax.tree_util.tree_map(lambda x: x[lo:hi] if x.ndim else x, st)


class Chunk:
    """One state advanced by the engine's compiled chunk: a warm-up call (compile), then timed calls.

    The cases of a part are timed in interleaved rounds (one call of each case per round, the fastest
    call kept), so that the load of a shared machine, which comes and goes, falls on all of them alike.
    """

    def __init__(self, a, eng, st):
        import jax

        self.a, self.eng = a, eng
        t0 = time.perf_counter()
        self.st, k = eng._chunk_fn(st, self._i(0), self._i(a.warmup))
        jax.block_until_ready(self.st)
        self.compile_s = time.perf_counter() - t0
        self.k = int(k)
        self.walls, self.rebuilds, self.loads = [], [], []

    @staticmethod
    def _i(x):
        import jax.numpy as jnp

        return jnp.asarray(x, jnp.int32)

    def timed(self) -> None:
        import jax

        r0 = int(self.st.rebuilds)
        t0 = time.perf_counter()
        new, k2 = self.eng._chunk_fn(self.st, self._i(self.k), self._i(self.a.steps))
        jax.block_until_ready(new)
        self.walls.append(time.perf_counter() - t0)
        self.loads.append(os.getloadavg()[0])
        if bool(new.overflow) or int(k2) - self.k != self.a.steps:
            raise RuntimeError(f"timing run invalid: overflow={bool(new.overflow)}, steps {int(k2) - self.k}")
        self.rebuilds.append(int(new.rebuilds) - r0)
        self.st, self.k = new, int(k2)

    def record(self) -> dict:
        B = self.st.box.shape[0]
        wall = min(self.walls)
        i = self.walls.index(wall)
        return {
            "B": B,
            "steps": self.a.steps,
            "wall_s": wall,
            "walls_s": self.walls,
            "warmup_incl_compile_s": self.compile_s,
            "rebuilds": self.rebuilds[i],
            "rebuilds_all": self.rebuilds,
            "loads_1min": self.loads,
            "neighbor_capacity": int(self.st.nbrs.idx.shape[-1]),
            "us_per_particle_step": 1e6 * wall / (self.a.steps * self.eng.model.n_contact * B),
        }


def timed_rounds(a, rec, cases: dict, extra: dict) -> None:
    """``repeats`` interleaved rounds over ``cases`` ({key: Chunk}); records written after each round."""
    for _ in range(a.repeats):
        for c in cases.values():
            c.timed()
        for key, c in cases.items():
            rec.add(key, {**extra[key], **c.record()})


# ----------------------------------------------------------------------------------------------
# parts
# ----------------------------------------------------------------------------------------------
class Recorder:
    def __init__(self, a, log):
        from jamjax.workflows.provenance import load_results, machine_info

        self.a, self.log = a, log
        self.machine = machine_info()
        self.doc = load_results(a.out, protocol(a), a.fresh and not a.child)
        self.doc.setdefault("machines", [])
        self.doc["machines"].append(self.machine)
        if a.redo and not a.child:
            self.doc["records"] = [r for r in self.doc["records"] if r.get("part") not in redo_parts(a.redo)]

    def done(self, key: str) -> bool:
        """Stored, and (timed cases) with all its rounds."""
        r = self.get(key)
        return r is not None and len(r.get("walls_s", [0] * self.a.repeats)) >= self.a.repeats

    def get(self, key: str):
        return next((r for r in self.doc["records"] if r.get("key") == key), None)

    def add(self, key: str, rec: dict) -> None:
        from jamjax.workflows.provenance import save_results

        rec = {
            "key": key,
            **rec,
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "load_avg_1min": os.getloadavg()[0],
            "machine": self.machine,
        }
        self.doc["records"] = [r for r in self.doc["records"] if r.get("key") != key] + [rec]
        save_results(self.a.out, self.doc)


def redo_parts(parts) -> set:
    """The record ``part`` names that ``--redo`` discards."""
    names = {
        "batch": ("batch", "serial", "states"),
        "jam": ("jam_batch", "jam_serial"),
        "profile": ("profile",),
        "devices": ("devices",),
    }
    return {x for p in parts for x in names[p]}


def part_batch(a, rec, states):
    from jamjax.engine.engine import Engine

    eng = Engine(timing_scene(a), devices=1, kernel=a.kernel)
    full = full_state(eng, states)
    cases, extra = {}, {}
    for B in sorted(set(a.batches)):
        if not rec.done(f"batch/B={B}"):
            cases[f"batch/B={B}"] = Chunk(a, eng, take(full, 0, B))
            extra[f"batch/B={B}"] = {"part": "batch"}
    for b in range(full.box.shape[0]):
        if not rec.done(f"serial/b={b}"):
            cases[f"serial/b={b}"] = Chunk(a, eng, take(full, b, b + 1))
            extra[f"serial/b={b}"] = {"part": "serial", "realization": b}
    rec.log(f"part batch: {len(cases)} cases compiled, {a.repeats} interleaved rounds of {a.steps} increments")
    timed_rounds(a, rec, cases, extra)
    for key in cases:
        r = rec.get(key)
        rec.log(
            f"{key}: {r['wall_s']:.2f} s, {r['us_per_particle_step']:.3f} us/particle-step per realization, "
            f"{r['rebuilds']} rebuilds (compile+warm-up {r['warmup_incl_compile_s']:.1f} s)"
        )


def part_jam(a, rec):
    import jax
    import numpy as np

    from jamjax.engine.engine import Engine, random_insertion

    sc = jam_scene(a)
    Bmax = max(a.batches)
    for b in range(Bmax):
        key = f"jam/serial/b={b}"
        if rec.done(key):
            continue
        t0 = time.perf_counter()
        eng = Engine(sc, devices=1, kernel=a.kernel)  # fresh: what one more call of jam() costs, compile included
        pos, L = random_insertion(sc.radius_array(), sc.phi_init, np.random.default_rng([sc.seed, b]))
        dof = jax.tree_util.tree_map(lambda x: x[None], eng.model.init_dof(pos))
        res, _ = eng.run(state=eng.init(1, dof_batch=dof, box_batch=L[None]))
        wall = time.perf_counter() - t0
        rec.add(
            key,
            {
                "part": "jam_serial",
                "realization": b,
                "wall_s": wall,
                "steps": res.steps[0],
                "phi_J": res.phi_J[0],
                "converged": res.converged[0],
                "rebuilds": res.rebuilds,
            },
        )
        rec.log(f"jam serial realization {b}: {wall:.1f} s, {res.steps[0]} steps, phi_J {res.phi_J[0]:.5f}")
    for B in sorted(set(a.batches)):
        key = f"jam/batch/B={B}"
        if rec.done(key) or B == 1:  # B = 1 is serial realization 0
            continue
        t0 = time.perf_counter()
        res, _ = Engine(sc, devices=1, kernel=a.kernel).run(B)
        wall = time.perf_counter() - t0
        rec.add(
            key,
            {
                "part": "jam_batch",
                "B": B,
                "wall_s": wall,
                "steps": res.steps,
                "phi_J": res.phi_J,
                "converged": res.converged,
                "rebuilds": res.rebuilds,
            },
        )
        rec.log(f"jam batched B={B}: {wall:.1f} s, steps max {max(res.steps)}, {res.rebuilds} rebuilds")


def part_profile(a, rec, states):
    from functools import partial

    import jax
    import jax.numpy as jnp

    from jamjax.engine.contact import remap_history
    from jamjax.engine.engine import Engine

    eng = Engine(timing_scene(a), devices=1, kernel=a.kernel)
    m, dt = eng.model, eng.dt
    full = full_state(eng, states)
    vm = jax.vmap

    def integrate_1(st):
        dof = vm(lambda d, f: m.kick(d, f, 0.5 * dt))(st.dof, st.force)
        box = st.box * (1.0 - st.strain)
        dof = vm(lambda d, b: m.drift(d, dt, b))(dof, box)
        return dof, box, vm(m.contact_positions)(dof, box)

    def integrate_2(dof, f):
        dof = vm(lambda d, ff: m.kick(d, ff, 0.5 * dt))(dof, f)
        return dof, vm(m.kinetic)(dof)[0]

    def check(s_c, s_ref, box, box_ref):
        return jnp.any(vm(eng._rebuild_needed)(s_c, s_ref, box, box_ref))

    def update(s_c, box, nbrs):
        return vm(lambda s, b, nb: nb.update(s, box=b))(s_c, box, nbrs)

    def remap(old_idx, hist, new_idx):
        return vm(partial(remap_history, n=m.n_contact))(old_idx, hist, new_idx)

    def forces(dof, box, idx, hist):
        return vm(
            lambda d, b, i, h: eng.pair_forces(
                eng.displacement, d.s, d.v, d.w, b, i, h, m.radius, m.body_mass, eng.law, eng.dt, eng.friction
            )[:3]
        )(dof, box, idx, hist)

    def measure(dof, box, idx, hist):
        return vm(eng._measure)(dof, box, idx, hist)

    jit = {
        k: jax.jit(f)
        for k, f in dict(
            integrate_1=integrate_1,
            integrate_2=integrate_2,
            check=check,
            update=update,
            remap=remap,
            forces=forces,
            measure=measure,
        ).items()
    }
    step = jax.jit(lambda st: eng._step(jnp.asarray(1, jnp.int32), st))  # k = 1: not a pressure-read step
    floor = jax.jit(lambda st: jnp.sum(st.ke))
    for B in sorted(set(a.profile_batches)):
        key = f"profile/B={B}"
        if rec.done(key):
            continue
        st, _ = eng._chunk_fn(take(full, 0, B), jnp.asarray(0, jnp.int32), jnp.asarray(a.warmup, jnp.int32))
        dof, box, s_c = jit["integrate_1"](st)
        new = jit["update"](s_c, box, st.nbrs)
        s_now = vm(m.contact_positions)(st.dof, st.box)  # a list just rebuilt here: the next step keeps it
        fresh = dataclasses.replace(st, nbrs=jit["update"](s_now, st.box, st.nbrs), s_ref=s_now, box_ref=st.box)
        stale = dataclasses.replace(fresh, s_ref=fresh.s_ref + 0.5)  # every sphere "moved": the step rebuilds
        keeps = int(step(fresh).rebuilds) == int(fresh.rebuilds)
        if not (keeps and int(step(stale).rebuilds) == int(stale.rebuilds) + 1):
            raise RuntimeError("profile: the prepared states do not (not) rebuild as intended")
        calls = {
            "dispatch_floor": (floor, (st,)),
            "integrate_1": (jit["integrate_1"], (st,)),
            "rebuild_check": (jit["check"], (s_c, st.s_ref, box, st.box_ref)),
            "neighbor_update": (jit["update"], (s_c, box, st.nbrs)),
            "contact_forces": (jit["forces"], (dof, box, new.idx, st.hist)),
            "measure": (jit["measure"], (dof, box, new.idx, st.hist)),
            "integrate_2": (jit["integrate_2"], (dof, st.force)),
            "step_no_rebuild": (step, (fresh,)),
            "step_with_rebuild": (step, (stale,)),
        }
        if st.hist is not None:
            calls["history_remap"] = (jit["remap"], (st.nbrs.idx, st.hist, new.idx))
        ts = {name: [] for name in calls}
        for fn, args in calls.values():
            jax.block_until_ready(fn(*args))  # compile
        for _ in range(a.reps):  # interleaved: a burst of load hits every piece alike
            for name, (fn, args) in calls.items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*args))
                ts[name].append(time.perf_counter() - t0)
        t = {name: statistics.median(v) for name, v in ts.items()}
        t.setdefault("history_remap", 0.0)
        chunk = rec.get(f"batch/B={B}")
        rebuild_rate = sum(chunk["rebuilds_all"]) / (chunk["steps"] * len(chunk["rebuilds_all"])) if chunk else None
        rec.add(
            key,
            {
                "part": "profile",
                "B": B,
                "n": a.n,
                "seconds_per_call": t,
                "rebuild_rate": rebuild_rate,
                "chunk_us_per_step": 1e6 * chunk["wall_s"] / chunk["steps"] if chunk else None,
            },
        )
        rec.log(
            f"profile B={B}: step {1e6 * t['step_no_rebuild']:.0f} us without rebuild, "
            f"{1e6 * t['step_with_rebuild']:.0f} us with"
        )


def part_devices(a, rec, states):
    import jax
    import numpy as np

    from jamjax.engine.devices import BatchPlacement, spread
    from jamjax.engine.engine import Engine

    N = a.devices
    eng = Engine(timing_scene(a), devices=1, kernel=a.kernel)
    full = full_state(eng, states)
    place = BatchPlacement(N)
    for B in sorted({b for b in a.batches if b % N == 0} | ({N} if N <= max(a.batches) else set())):
        keys = {d: f"devices/N={N}/B={B}/d={d}" for d in (1, N)}
        if all(rec.done(k) for k in keys.values()):
            continue
        cases, extra = {}, {}
        for d, key in keys.items():  # both, always: the N-device positions are compared with the 1-device ones
            st = take(full, 0, B)
            if d > 1:
                st = place.put(st, B)
                if spread(st) != d:
                    raise RuntimeError(f"the state spans {spread(st)} devices, not {d}")
            cases[key] = Chunk(a, eng, st)
            extra[key] = {
                "part": "devices",
                "forced_host_devices": N,
                "used_devices": d,
                "placement": place.describe(B) if d > 1 else {"devices": 1, "sharded": False},
                "visible_devices": [str(x) for x in jax.devices()],
            }
        timed_rounds(a, rec, cases, extra)
        ends = {d: np.asarray(cases[k].st.dof.s) for d, k in keys.items()}
        r = rec.get(keys[N])
        r["max_abs_ds_vs_1_device"] = float(np.max(np.abs(ends[N] - ends[1])))
        r["end_spread"] = spread(cases[keys[N]].st)
        rec.add(keys[N], {k: v for k, v in r.items() if k not in ("key", "date", "load_avg_1min", "machine")})
        for d, k in keys.items():
            r = rec.get(k)
            rec.log(
                f"B={B} on {d} device(s): {r['wall_s']:.2f} s, {r['us_per_particle_step']:.3f} us/particle-step "
                f"per realization (compile+warm-up {r['warmup_incl_compile_s']:.1f} s)"
            )


def run_devices(a, rec, log):
    """Part ``devices`` here when N devices exist, else in a child with N forced CPU host devices."""
    import jax

    from jamjax.engine.devices import forced_host_env

    if a.child or jax.local_device_count() >= a.devices:
        part_devices(a, rec, compressed_states(a, log))
        return
    if jax.default_backend() != "cpu":
        raise SystemExit(
            f"--devices {a.devices}: only {jax.local_device_count()} {jax.default_backend()} "
            "device(s) here, and host devices can be forced on CPU only"
        )
    argv = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        "--parts",
        "devices",
        "--devices",
        str(a.devices),
        "--n",
        str(a.n),
        "--mu",
        repr(a.mu),
        "--steps",
        str(a.steps),
        "--warmup",
        str(a.warmup),
        "--repeats",
        str(a.repeats),
        "--prep-rate",
        repr(a.prep_rate),
        "--prep-phi",
        repr(a.prep_phi),
        "--reps",
        str(a.reps),
        "--jam-n",
        str(a.jam_n),
        "--jam-max-steps",
        str(a.jam_max_steps),
        "--seed",
        str(a.seed),
        "--out",
        str(a.out),
        "--kernel",
        a.kernel,
        "--batches",
        *map(str, a.batches),
    ]
    log(f"part devices: child process with {a.devices} forced CPU host devices")
    env = forced_host_env(a.devices)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    r = subprocess.run(argv, env=env)
    if r.returncode:
        raise SystemExit(f"the devices child failed (exit {r.returncode})")


# ----------------------------------------------------------------------------------------------
# tables
# ----------------------------------------------------------------------------------------------
def tables(doc: dict) -> str:
    R = {r["key"]: r for r in doc["records"]}
    pr = doc["protocol"]
    lines = []
    ms = doc.get("machines") or [{}]
    m = ms[-1]
    lines.append(
        f"{m.get('date', '?')[:10]}, {m.get('cpu_model', '?')}, {m.get('cores', '?')} cores, "
        f"jax {m.get('jax_version', '?')} ({m.get('jax_backend', '?')}); n={pr['n']}, mu={pr['mu']}, "
        f"{pr['steps']} timed increments (fastest of {pr['repeats']}), 1-min load at start "
        f"{m.get('load_avg_1min', float('nan')):.1f}"
    )
    serial = sorted((r for r in R.values() if r.get("part") == "serial"), key=lambda r: r["realization"])
    batch = sorted((r for r in R.values() if r.get("part") == "batch"), key=lambda r: r["B"])
    if batch:
        sti = R.get("states", {})
        desc = (
            f"phi {min(sti['phi']):.3f}, z {sum(sti['z']) / len(sti['z']):.2f}, p/E "
            f"{sum(sti['p_over_E']) / len(sti['p_over_E']):.1e}"
            if sti
            else ""
        )
        lines += [
            "",
            f"**Fixed increments, compressed states ({desc})** (µs per particle-step per realization; the "
            "compile is not in the walls)",
            "",
            "| B | batched wall (s) | batched µs | serial wall, sum of B runs (s) | serial µs | speedup "
            "(serial / batched) | rebuilds batched / serial (sum) | load |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in batch:
            B = r["B"]
            ser = serial[:B] if len(serial) >= B else None
            if ser:
                sw = sum(s["wall_s"] for s in ser)
                sus = 1e6 * sw / (r["steps"] * pr["n"] * B)
                lines.append(
                    f"| {B} | {r['wall_s']:.2f} | {r['us_per_particle_step']:.3f} | {sw:.2f} | {sus:.3f} | "
                    f"{sw / r['wall_s']:.2f} | {r['rebuilds']} / {sum(s['rebuilds'] for s in ser)} | "
                    f"{r['load_avg_1min']:.1f} |"
                )
            else:
                lines.append(
                    f"| {B} | {r['wall_s']:.2f} | {r['us_per_particle_step']:.3f} | — | — | — | "
                    f"{r['rebuilds']} / — | {r['load_avg_1min']:.1f} |"
                )
        comp = ", ".join(f"B={r['B']}: {r['warmup_incl_compile_s']:.1f} s" for r in batch)
        lines += ["", f"Compile + {pr['warmup']} warm-up increments: {comp}."]
    js = sorted((r for r in R.values() if r.get("part") == "jam_serial"), key=lambda r: r["realization"])
    jb = sorted((r for r in R.values() if r.get("part") == "jam_batch"), key=lambda r: r["B"])
    if js:
        lines += [
            "",
            f"**Full jam, n={pr['jam_n']}, mu=0.2** (compile included; serial = a fresh Engine per realization)",
            "",
            "| B | batched wall (s) | serial wall, sum (s) | speedup | steps batched (max) | steps serial "
            "(max) | max abs. phi_J difference | all jammed |",
            "|---|---|---|---|---|---|---|---|",
        ]
        rows = [
            {
                "B": 1,
                "wall_s": js[0]["wall_s"],
                "steps": [js[0]["steps"]],
                "phi_J": [js[0]["phi_J"]],
                "converged": [js[0]["converged"]],
            }
        ] + jb
        for r in rows:
            B = r["B"]
            if len(js) < B:
                continue
            ser = js[:B]
            sw = sum(s["wall_s"] for s in ser)
            dphi = max(abs(p - s["phi_J"]) for p, s in zip(r["phi_J"], ser))
            ok = all(r["converged"]) and all(s["converged"] for s in ser)
            lines.append(
                f"| {B} | {r['wall_s']:.1f} | {sw:.1f} | {sw / r['wall_s']:.2f} | {max(r['steps']):,} | "
                f"{max(s['steps'] for s in ser):,} | {dphi:.1e} | {ok} |"
            )
    prof = sorted((r for r in R.values() if r.get("part") == "profile"), key=lambda r: r["B"])
    for r in prof:
        t = r["seconds_per_call"]
        f = r["rebuild_rate"]
        floor = t["dispatch_floor"]
        net = lambda k: max(0.0, t[k] - floor)  # noqa: E731, B023  (used within this iteration)
        rows = [
            ("integration (half kicks, drift, contact positions, KE)", net("integrate_1") + net("integrate_2"), 1),
            ("rebuild test", net("rebuild_check"), 1),
            ("neighbour-list update", net("neighbor_update"), f),
            ("history remap", net("history_remap"), f),
            ("contact_forces", net("contact_forces"), 1),
            ("rest of the measurement (drag, virial, pressure)", max(0.0, net("measure") - net("contact_forces")), 1),
        ]
        pieces = net("integrate_1") + net("integrate_2") + net("rebuild_check") + net("measure")
        rows.append(("remainder: whole step alone − pieces above", net("step_no_rebuild") - pieces, 1))
        step = net("step_no_rebuild") + (f or 0.0) * (t["step_with_rebuild"] - t["step_no_rebuild"])
        B = r["B"]
        lines += [
            "",
            f"**One step, B={B}, n={r['n']}** (separately jitted pieces, median of {pr['reps']} calls, "
            f"dispatch floor {1e6 * floor:.0f} µs subtracted; rebuild rate "
            f"{f if f is not None else float('nan'):.3f} per step)",
            "",
            "| piece | µs per call | calls per step | µs per step | share |",
            "|---|---|---|---|---|",
        ]
        for name, sec, calls in rows:
            c = calls if calls is not None else float("nan")
            lines.append(f"| {name} | {1e6 * sec:.0f} | {c:.3f} | {1e6 * sec * c:.0f} | {100 * sec * c / step:.0f} % |")
        lines.append(
            f"| whole step without rebuild / with rebuild | {1e6 * t['step_no_rebuild']:.0f} / "
            f"{1e6 * t['step_with_rebuild']:.0f} | | | |"
        )
        if r.get("chunk_us_per_step"):
            lines.append(f"| step in the compiled chunk (part batch) | | | {r['chunk_us_per_step']:.0f} | |")
    dv = sorted(
        (r for r in R.values() if r.get("part") == "devices"),
        key=lambda r: (r["forced_host_devices"], r["B"], r["used_devices"]),
    )
    if dv:
        lines += [
            "",
            "**Realizations spread over devices** (forced CPU host devices on the same cores)",
            "",
            "| B | devices | realizations per device | wall (s) | µs per particle-step per realization | "
            "speedup vs 1 device | max abs. position difference vs 1 device | compile + warm-up (s) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        one = {(r["forced_host_devices"], r["B"]): r["wall_s"] for r in dv if r["used_devices"] == 1}
        for r in dv:
            base = one.get((r["forced_host_devices"], r["B"]))
            ds = r.get("max_abs_ds_vs_1_device")
            lines.append(
                f"| {r['B']} | {r['used_devices']} | {r['B'] // r['used_devices']} | {r['wall_s']:.2f} | "
                f"{r['us_per_particle_step']:.3f} | {base / r['wall_s']:.2f} | "
                f"{'—' if ds is None else f'{ds:.1e}'} | {r['warmup_incl_compile_s']:.1f} |"
            )
    return "\n".join(lines)


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax  # noqa: F401  (jamjax enables float64 at import)
    from rich.console import Console

    import jamjax  # noqa: F401

    console = Console(stderr=True, width=140)
    log = lambda msg: console.log(msg)  # noqa: E731
    rec = Recorder(a, log)
    if a.child:
        run_devices(a, rec, log)
        return 0
    states = compressed_states(a, log) if {"batch", "profile"} & set(a.parts) else None
    if states is not None:
        rec.add("states", {"part": "states", **states["info"]})
    if "batch" in a.parts:
        part_batch(a, rec, states)
    if "jam" in a.parts:
        part_jam(a, rec)
    if "profile" in a.parts:
        part_profile(a, rec, states)
    if "devices" in a.parts:
        run_devices(a, rec, log)
    from jamjax.workflows.provenance import load_results

    doc = load_results(a.out, protocol(a), False)
    print(tables(doc))
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
