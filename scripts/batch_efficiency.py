"""Batch efficiency: what B realizations cost in one vmapped call against B serial runs, where one step's
time goes, and B realizations spread over several devices.

Scene: ``--n`` Hertz-history spheres at friction ``--mu``. Parts (``--parts``):

* ``batch``: ``max(--batches)`` distinct dense states, random insertions compressed together by the
  engine to phi ``--prep-phi`` (:func:`jamjax.workflows.bench.compressed_states`, at ``--prep-rate``
  strain per increment; kept beside the results and reused when the parameters match). From them,
  ``--steps`` timed increments at a constant 1e-6 strain per increment with the stop disabled
  (:func:`jamjax.workflows.bench.timing_protocol`, as scripts/bench_vs_lammps.py): B realizations in one
  vmapped call for every B of ``--batches``, and the same realizations one at a time. Every run
  carries the neighbour capacity of the largest batch (one ``Engine.state_from_arrays`` sliced), so
  the work per pair slot is the same and only the batching differs. One compile per B, timed apart (a
  warm-up call). All cases are timed in ``--repeats`` interleaved rounds, the fastest call of each kept
  (:class:`jamjax.workflows.bench.TimedRun`), so that a shared machine's load falls on all of them
  alike. Reported: µs per particle-step per realization, and the speedup = (sum of the B serial walls)
  / (batched wall).
* ``jam``: a full jam of a small scene (``--jam-n`` spheres, mu = 0.2,
  :func:`jamjax.workflows.bench.fast_protocol`) for the same realizations batched (``Engine.run(B)``)
  and serially (a fresh ``Engine`` per realization started from the same insertion, as B calls of
  ``jam`` would), compile included: what a user waits for. A batch runs until its slowest member has
  jammed and rebuilds when any member needs to, so its phi_J may differ from the serial run's at
  round-off level; the largest difference is reported.
* ``profile``: one step of the dense states split into public pieces, each jitted on its own and
  timed over ``--reps`` interleaved calls (median): integration (the model's half kicks, drift,
  contact positions and kinetic energy), the neighbour-list update (jax-md ``nbrs.update``), the
  history remap (:func:`jamjax.engine.contact.remap_history`), the contact forces (``Engine.forces``
  without drag), the whole measurement (``Engine.forces`` with drag, kinetic energy, pressure) and the
  controller (:func:`jamjax.engine.controller.pressure_control` and ``jammed``). Update and remap run
  only at a rebuild: their per-step cost is weighted by the rebuild rate measured in part ``batch``.
  The whole step is timed as one increment of ``Engine.advance`` from a state that does not rebuild
  and from one that must; that call also carries the driver's per-call bookkeeping, and the rebuild
  test is not timed on its own (the engine does not expose it): both are in the remainder, the whole
  step minus the pieces. Pieces called alone lose the fusion across piece boundaries and pay a
  per-call cost, so they need not add up to the step inside the compiled chunk; the table shows both.
* ``devices`` (only with ``--devices N``): this script again, in a child process with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (or in this process where N devices already
  exist, e.g. GPUs), timing B = N and the batches of ``--batches`` that N divides, on 1 device and
  spread over N (``jamjax.engine.devices.BatchPlacement(N)``, what ``Engine(devices=N)`` uses), and checking
  that both give the same positions.

Results: ``--out`` (``{"protocol", "records"}``, each record with the machine, the date and the 1-min
load), written after each case (timed parts: after each interleaved round); a rerun skips the cases
already there (``--redo PART`` re-measures a part, ``--fresh`` starts over). Markdown tables are printed
at the end. ``--smoke`` runs every part but ``devices`` on 64 spheres for a few increments, into a temp
folder. Results: docs/reports/batch.md.

Usage::

    nice -n 10 .venv/bin/python scripts/batch_efficiency.py --devices 2
    ... --parts batch profile --steps 300 --batches 1 5 10 --reps 10
    .venv/bin/python scripts/batch_efficiency.py --smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("batch", "jam", "profile", "devices")
RATE = 1e-6  # strain per increment while timing
DEFAULTS = dict(
    n=1000,
    prep_rate=5e-5,
    steps=300,
    warmup=20,
    repeats=2,
    batches=[1, 5, 10],
    prep_phi=0.57,
    reps=30,
    profile_batches=[1, 5, 10],
    jam_n=64,
    jam_max_steps=60000,
)
SMOKE = dict(
    n=64,
    prep_rate=5e-4,
    steps=10,
    warmup=5,
    repeats=1,
    batches=[1, 2],
    prep_phi=0.45,
    reps=2,
    profile_batches=[1],
    jam_n=64,
    jam_max_steps=200,
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=None, help="spheres per realization (default 1000)")
    p.add_argument("--mu", type=float, default=0.2)
    p.add_argument("--steps", type=int, default=None, help="timed increments per measurement (default 300)")
    p.add_argument("--warmup", type=int, default=None, help="untimed increments first (compiles; default 20)")
    p.add_argument("--repeats", type=int, default=None, help="timed measurements per case, the fastest kept (2)")
    p.add_argument("--batches", type=int, nargs="+", default=None, help="default 1 5 10")
    p.add_argument("--prep-rate", type=float, default=None, help="strain cap per increment making the dense states")
    p.add_argument("--prep-phi", type=float, default=None, help="packing fraction of the dense states (0.57)")
    p.add_argument("--reps", type=int, default=None, help="calls per profiled piece (default 30)")
    p.add_argument("--profile-batches", type=int, nargs="+", default=None, help="default 1 5 10")
    p.add_argument("--jam-n", type=int, default=None, help="particles of the full-jam scene (default 64)")
    p.add_argument("--jam-max-steps", type=int, default=None, help="step budget of the full-jam scene (60000)")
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
    p.add_argument("--smoke", action="store_true", help="every part but devices, tiny, in a temp folder")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    for key, val in (SMOKE if a.smoke else DEFAULTS).items():
        if getattr(a, key) is None:
            setattr(a, key, val)
    if a.out is None:
        folder = bench.smoke_folder(None, "batch_efficiency") if a.smoke else ROOT / "out"
        a.out = folder / ("batch_efficiency.json" if a.kernel == "jax" else f"batch_efficiency_{a.kernel}.json")
    if a.n < 2 or a.jam_n < 2 or a.jam_max_steps < 1 or a.steps < 1 or a.warmup < 1 or a.repeats < 1 or a.reps < 1:
        p.error("--n, --jam-n >= 2 and --steps, --warmup, --repeats, --reps, --jam-max-steps >= 1 are required")
    if any(b < 1 for b in a.batches + a.profile_batches):
        p.error("batch sizes must be >= 1")
    if "profile" in a.parts and max(a.profile_batches) > max(a.batches):
        p.error("--profile-batches may not exceed the largest of --batches (the dense states made)")
    if not (math.isfinite(a.mu) and a.mu >= 0):
        p.error(f"--mu must be finite and >= 0, got {a.mu}")
    if not (0 < a.prep_rate <= 1e-2):
        p.error("--prep-rate must be in (0, 1e-2]")
    if not (0.3 < a.prep_phi < 0.64):
        p.error("--prep-phi must be in (0.3, 0.64)")
    if a.devices is not None and a.devices < 2:
        p.error("--devices N needs N >= 2")
    if "devices" in a.parts and a.devices is None:
        a.parts = [x for x in a.parts if x != "devices"]
    return a


def protocol(a) -> dict:
    keys = ("n", "mu", "steps", "warmup", "repeats", "prep_rate", "prep_phi", "reps", "jam_n", "jam_max_steps",
            "seed", "kernel")  # fmt: skip
    return {**{k: getattr(a, k) for k in keys}, "batches": sorted(a.batches), "rate": RATE, "version": 2}


# ----------------------------------------------------------------------------------------------
# scenes, dense states
# ----------------------------------------------------------------------------------------------
def system(a):
    from jamjax.engine import System

    return System(n=a.n, mu=a.mu)


def timing_engine(a):
    """The engine every timed part shares (one compile per batch size serves parts batch and profile)."""
    from jamjax.engine import Engine

    return Engine(system(a), bench.timing_protocol(RATE), devices=1, kernel=a.kernel, chunk=max(a.steps, a.warmup))


def dense_states(a, log) -> dict:
    """``max(batches)`` distinct dense states (numpy), made once and kept beside the results."""
    cache = a.out.with_name(a.out.stem + "_states.npz")
    if a.fresh and not a.child and cache.exists():
        cache.unlink()
    B = max(a.batches)
    log(f"dense states: {B} realizations of n={a.n} to phi {a.prep_phi} (cached in {cache.name})")
    states = bench.compressed_states(system(a), a.prep_phi, B, a.seed, rate=a.prep_rate, kernel=a.kernel, cache=cache)
    info = states["info"]
    log(
        f"dense states: {info['increments']} increments, {info['prep_s']:.0f} s, phi {min(info['phi']):.3f}, "
        f"z {sum(info['contacts_per_particle']) / B:.2f}, p/E {sum(info['p_over_E']) / B:.2e} ({info['stop']})"
    )
    return states


def take(st, lo, hi):
    """Realizations ``lo:hi`` of a state (the rank-0 batch-wide scalars kept)."""
    import jax

    return jax.tree_util.tree_map(lambda x: x[lo:hi] if x.ndim else x, st)


def timed_rounds(a, rec, cases: dict, extra: dict) -> None:
    """``repeats`` interleaved rounds over ``cases`` ({key: TimedRun}); records written after each round."""
    for _ in range(a.repeats):
        for c in cases.values():
            c.timed(a.steps)
        for key, c in cases.items():
            rec.add(key, {**extra[key], **c.record()})


# ----------------------------------------------------------------------------------------------
# parts
# ----------------------------------------------------------------------------------------------
class Recorder(bench.ResultsFile):
    """The results file, with the logger, the rounds check and ``--redo``."""

    def __init__(self, a, log):
        super().__init__(a.out, protocol(a), a.fresh and not a.child)
        self.a, self.log = a, log
        if a.redo and not a.child:
            self.discard(lambda r: r.get("part") not in redo_parts(a.redo))

    def done(self, key: str) -> bool:
        """Stored, and (timed cases) with all its rounds."""
        r = self.get(key)
        return r is not None and len(r.get("walls_s", [0] * self.a.repeats)) >= self.a.repeats


def redo_parts(parts) -> set:
    """The record ``part`` names that ``--redo`` discards."""
    names = {
        "batch": ("batch", "serial", "states"),
        "jam": ("jam_batch", "jam_serial"),
        "profile": ("profile",),
        "devices": ("devices",),
    }
    return {x for p in parts for x in names[p]}


def part_batch(a, rec, eng, states):
    full = bench.state_of(eng, states, range(len(states["box"])))
    cases, extra = {}, {}
    for B in sorted(set(a.batches)):
        if not rec.done(f"batch/B={B}"):
            cases[f"batch/B={B}"] = bench.TimedRun(eng, take(full, 0, B), a.warmup)
            extra[f"batch/B={B}"] = {"part": "batch"}
    for b in range(full.box.shape[0]):
        if not rec.done(f"serial/b={b}"):
            cases[f"serial/b={b}"] = bench.TimedRun(eng, take(full, b, b + 1), a.warmup)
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
    from jamjax.engine import Engine, System

    sy = System(n=a.jam_n, mu=0.2)
    pr = bench.fast_protocol(max_steps=a.jam_max_steps)
    seed = a.seed + 1
    Bmax = max(a.batches)
    starts = bench.inserted_states(sy, pr.phi_init, Bmax, seed)  # realization b: what Engine.init(B) places
    for b in range(Bmax):
        key = f"jam/serial/b={b}"
        if rec.done(key):
            continue
        t0 = time.perf_counter()
        eng = Engine(sy, pr, devices=1, kernel=a.kernel)  # fresh: what one more call of jam() costs, compile included
        res, _ = eng.run(state=bench.state_of(eng, starts, [b]))
        wall = time.perf_counter() - t0
        rec.add(key, {"part": "jam_serial", "realization": b, "wall_s": wall, "steps": res.steps[0],
                      "phi_J": res.phi_J[0], "converged": res.converged[0], "rebuilds": res.rebuilds})  # fmt: skip
        rec.log(f"jam serial realization {b}: {wall:.1f} s, {res.steps[0]} steps, phi_J {res.phi_J[0]:.5f}")
    for B in sorted(set(a.batches)):
        key = f"jam/batch/B={B}"
        if rec.done(key) or B == 1:  # B = 1 is serial realization 0
            continue
        t0 = time.perf_counter()
        res, _ = Engine(sy, pr, devices=1, kernel=a.kernel).run(B, seed=seed)
        wall = time.perf_counter() - t0
        rec.add(key, {"part": "jam_batch", "B": B, "wall_s": wall, "steps": res.steps, "phi_J": res.phi_J,
                      "converged": res.converged, "rebuilds": res.rebuilds})  # fmt: skip
        rec.log(f"jam batched B={B}: {wall:.1f} s, steps max {max(res.steps)}, {res.rebuilds} rebuilds")


def profile_pieces(eng):
    """The public pieces of one step, batched over lanes and jitted one by one: ``{name: function}``."""
    from functools import partial

    import jax
    import jax.numpy as jnp

    from jamjax.engine.contact import remap_history
    from jamjax.engine.controller import jammed, pressure_control

    m, vm = eng.model, jax.vmap

    def integrate_1(st):  # half kick, box, drift, contact positions
        P = st.params
        dof = vm(lambda d, f, dt: m.kick(d, f, 0.5 * dt))(st.dof, st.force, P.dt)
        box = st.box * (1.0 - st.strain)
        dof = vm(m.drift)(dof, P.dt, box)
        return dof, box, vm(m.contact_positions)(dof, box)

    def integrate_2(dof, force, dt):  # half kick, kinetic energy
        dof = vm(lambda d, f, h: m.kick(d, f, 0.5 * h))(dof, force, dt)
        return dof, vm(m.kinetic)(dof)[0]

    def update(s_c, box, nbrs):
        return vm(lambda s, b, nb: nb.update(s, box=b))(s_c, box, nbrs)

    def remap(old_idx, hist, new_idx):
        return vm(partial(remap_history, n=m.n_contact))(old_idx, hist, new_idx)

    def contact_forces(dof, box, idx, hist, params):
        return vm(lambda d, b, i, h, p: eng.forces(d, b, i, h, p, drag=False))(dof, box, idx, hist, params)

    def measure(dof, box, idx, hist, params):  # forces with drag, kinetic energy, per-axis pressure
        f, h, virial, contacts = vm(lambda d, b, i, hh, p: eng.forces(d, b, i, hh, p))(dof, box, idx, hist, params)
        ke, kin = vm(m.kinetic)(dof)
        return f, h, (virial + kin) / jnp.prod(box, axis=1)[:, None], ke, contacts

    def controller(st):  # the fixed-schedule update of the timing protocol, and the stop
        P = st.params
        pr = st.pressure / P.p_target[:, None]
        read = (st.steps % P.read_every) == 0
        strain, hold = pressure_control(pr, st.hold, st.strain, read, P.gain, P.rate, P.band, xp=jnp)
        return strain, hold, jammed(pr, hold, st.ke, P.ke_stop, P.band, xp=jnp)

    fns = dict(integrate_1=integrate_1, integrate_2=integrate_2, update=update, remap=remap,
               contact_forces=contact_forces, measure=measure, controller=controller,
               dispatch_floor=lambda st: jnp.sum(st.ke))  # fmt: skip
    return {k: jax.jit(f) for k, f in fns.items()}


def part_profile(a, rec, eng, states):
    import jax

    if eng.protocol.schedule != "fixed":
        raise SystemExit("the profile times the fixed-schedule controller")
    jit = profile_pieces(eng)
    full = bench.state_of(eng, states, range(len(states["box"])))
    vm = jax.vmap
    one = lambda s: eng.advance(s, 1)[0]  # noqa: E731  (one increment through the public driver)
    for B in sorted(set(a.profile_batches)):
        key = f"profile/B={B}"
        if rec.done(key):
            continue
        st = bench.TimedRun(eng, take(full, 0, B), a.warmup).st
        dof, box, s_c = jit["integrate_1"](st)
        new = jit["update"](s_c, box, st.nbrs)
        s_now = vm(eng.model.contact_positions)(st.dof, st.box)  # a list just rebuilt here: the next step keeps it
        nbrs = jit["update"](s_now, st.box, st.nbrs)
        hist = None if st.hist is None else jit["remap"](st.nbrs.idx, st.hist, nbrs.idx)
        fresh = dataclasses.replace(st, nbrs=nbrs, hist=hist, s_ref=s_now, box_ref=st.box)
        stale = dataclasses.replace(fresh, s_ref=fresh.s_ref + 0.5)  # every sphere "moved": the step rebuilds
        if not (
            int(one(fresh).rebuilds) == int(fresh.rebuilds) and int(one(stale).rebuilds) == int(stale.rebuilds) + 1
        ):
            raise RuntimeError("profile: the prepared states do not (not) rebuild as intended")
        calls = {
            "dispatch_floor": (jit["dispatch_floor"], (st,)),
            "integrate_1": (jit["integrate_1"], (st,)),
            "neighbor_update": (jit["update"], (s_c, box, st.nbrs)),
            "contact_forces": (jit["contact_forces"], (dof, box, new.idx, st.hist, st.params)),
            "measure": (jit["measure"], (dof, box, new.idx, st.hist, st.params)),
            "integrate_2": (jit["integrate_2"], (dof, st.force, st.params.dt)),
            "controller": (jit["controller"], (st,)),
            "step_no_rebuild": (one, (fresh,)),
            "step_with_rebuild": (one, (stale,)),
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
        rec.add(key, {"part": "profile", "B": B, "n": a.n, "seconds_per_call": t, "rebuild_rate": rebuild_rate,
                      "chunk_us_per_step": 1e6 * chunk["wall_s"] / chunk["steps"] if chunk else None})  # fmt: skip
        rec.log(
            f"profile B={B}: one increment {1e6 * t['step_no_rebuild']:.0f} us without rebuild, "
            f"{1e6 * t['step_with_rebuild']:.0f} us with"
        )


def part_devices(a, rec, states):
    import jax
    import numpy as np

    from jamjax.engine.devices import BatchPlacement, spread

    N = a.devices
    eng = timing_engine(a)
    full = bench.state_of(eng, states, range(len(states["box"])))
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
            cases[key] = bench.TimedRun(eng, st, a.warmup)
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
        rec.add(keys[N], {k: v for k, v in r.items() if k not in ("key", "machine")})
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
        part_devices(a, rec, dense_states(a, log))
        return
    if jax.default_backend() != "cpu":
        raise SystemExit(
            f"--devices {a.devices}: only {jax.local_device_count()} {jax.default_backend()} "
            "device(s) here, and host devices can be forced on CPU only"
        )
    argv = [sys.executable, str(Path(__file__).resolve()), "--child", "--parts", "devices", "--devices",
            str(a.devices), "--n", str(a.n), "--mu", repr(a.mu), "--steps", str(a.steps), "--warmup", str(a.warmup),
            "--repeats", str(a.repeats), "--prep-rate", repr(a.prep_rate), "--prep-phi", repr(a.prep_phi),
            "--reps", str(a.reps), "--jam-n", str(a.jam_n), "--jam-max-steps", str(a.jam_max_steps), "--seed",
            str(a.seed), "--out", str(a.out), "--kernel", a.kernel, "--batches", *map(str, a.batches),
            "--profile-batches", *map(str, a.profile_batches)]  # fmt: skip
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
    m = doc["records"][-1]["machine"] if doc["records"] else {}
    lines.append(
        f"{bench.machine_line(m)}; n={pr['n']}, mu={pr['mu']}, {pr['steps']} timed increments "
        f"(fastest of {pr['repeats']})"
    )
    serial = sorted((r for r in R.values() if r.get("part") == "serial"), key=lambda r: r["realization"])
    batch = sorted((r for r in R.values() if r.get("part") == "batch"), key=lambda r: r["B"])
    if batch:
        sti = R.get("states", {})
        desc = (
            f"phi {min(sti['phi']):.3f}, z {sum(sti['contacts_per_particle']) / len(sti['phi']):.2f}, p/E "
            f"{sum(sti['p_over_E']) / len(sti['p_over_E']):.1e}"
            if sti
            else ""
        )
        lines += [
            "",
            f"**Fixed increments, dense states ({desc})** (µs per particle-step per realization; the "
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
                    f"{r['machine']['load_avg_1min']:.1f} |"
                )
            else:
                lines.append(
                    f"| {B} | {r['wall_s']:.2f} | {r['us_per_particle_step']:.3f} | — | — | — | "
                    f"{r['rebuilds']} / — | {r['machine']['load_avg_1min']:.1f} |"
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
            ("neighbour-list update", net("neighbor_update"), f),
            ("history remap", net("history_remap"), f),
            ("contact forces (Engine.forces without drag)", net("contact_forces"), 1),
            ("rest of the measurement (drag, KE, pressure)", max(0.0, net("measure") - net("contact_forces")), 1),
            ("controller (pressure_control, jammed)", net("controller"), 1),
        ]
        pieces = net("integrate_1") + net("integrate_2") + net("measure") + net("controller")
        rows.append(
            (
                "remainder: one increment of Engine.advance − pieces above (rebuild test, selects, driver)",
                net("step_no_rebuild") - pieces,
                1,
            )
        )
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
            f"| one increment of Engine.advance, without rebuild / with rebuild | {1e6 * t['step_no_rebuild']:.0f} / "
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
    from rich.console import Console

    console = Console(stderr=True, width=140)
    log = lambda msg: console.log(msg)  # noqa: E731
    rec = Recorder(a, log)
    if a.child:
        run_devices(a, rec, log)
        return 0
    eng = timing_engine(a) if {"batch", "profile"} & set(a.parts) else None
    states = dense_states(a, log) if eng is not None else None
    if states is not None:
        rec.add("states", {"part": "states", **states["info"]})
    if "batch" in a.parts:
        part_batch(a, rec, eng, states)
    if "jam" in a.parts:
        part_jam(a, rec)
    if "profile" in a.parts:
        part_profile(a, rec, eng, states)
    if "devices" in a.parts:
        run_devices(a, rec, log)
    print(tables(bench.ResultsFile(a.out, protocol(a)).doc))
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
