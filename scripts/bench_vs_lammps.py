"""Cost per particle-step of jamjax and LAMMPS on the same scene and starting states; ``--jam``: whole jams.

Step timing (the default)
-------------------------
Scene: ``--n`` monodisperse Hertz-history spheres at friction ``--mu``, with the engine's contact law
and time step (reduced units, which LAMMPS runs as ``units lj`` with diameter 1 and mass 1). Two
starting states, both made by jamjax and handed to LAMMPS through a data file (positions, velocities,
angular velocities):

* ``dense``: random insertions compressed by the engine at a constant strain rate until phi reaches
  ``--dense-phi`` (:func:`jamjax.workflows.bench.compressed_states`);
* ``dilute``: the engine's random insertion at phi = 0.1, the paper's start.

From each state both codes run ``--warmup`` untimed and then ``--steps`` timed increments while the box
shrinks by a constant strain per increment on every axis (LAMMPS: ``fix deform ... trate``; jamjax: its
pressure controller pinned at the cap with the jamming stop disabled,
:func:`jamjax.workflows.bench.timing_protocol`). LAMMPS: 1 MPI rank, ``pair_style gran/hertz/history``,
``fix nve/sphere``, jamjax's background drag as ``fix viscous`` and ``fix viscous/sphere``, the same
neighbour skin (:func:`jamjax.lammps.run.sphere_commands`). jamjax: ``Engine.advance`` timed after a
warm-up that compiles it (:class:`jamjax.workflows.bench.TimedRun`), for every batch size B
(``--batches``, B copies of the state), dtype and pair kernel. The reported cost is wall time /
(steps x N x B) in microseconds; the start and end pressures of both codes are kept as a cross-check.

Without a usable ``lammps`` module (or with ``--lammps off``) only the jamjax half runs (exit status 0);
``--codes`` picks the codes that run, here and with ``--jam``.

``--jam``: time to jam, side by side
------------------------------------
Full isostatic jams of the same scenes in both codes, ``--realizations`` each (realization b starts from
jamjax's insertion ``[seed, b]`` in both codes; jamjax vmaps them, LAMMPS runs them one after the other
on 1 MPI rank, driven by :mod:`jamjax.lammps.run` with jamjax's own controller rule). Cases:

* ``spheres``: ``--n`` spheres at ``--mu``;
* ``grains``: ``--grains`` rigid regular rough grains at d_sp 0.2 (``--library``, built if missing),
  ``fix rigid/small`` in LAMMPS with intra-grain pairs excluded.

Two comparisons per case:

* ``like``: the same protocol in both codes, :func:`jamjax.workflows.bench.quick_protocol`
  (``--like-rate`` sets another strain cap for both);
* ``switch``: jamjax at its default (:meth:`Protocol.default` for spheres, :meth:`Protocol.default_grains`
  for grains) against LAMMPS at :meth:`Protocol.paper`: what a user switching tools gets.
  ``--switch-grains`` sets the grain count of this comparison (default ``--grains``).

Each run (case, code, protocol) is stored in ``--jam-out`` when it finishes (a LAMMPS realization as soon
as it finishes) and skipped on a rerun when a run with the same parameters is stored (``--redo`` runs it
again); ``--codes jamjax`` reruns only the jamjax rows. A markdown table (phi_J mean +- std, steps, wall,
time ratio jamjax / LAMMPS) is printed. Results: docs/reports/benchmarks.md.

Usage::

    LD_LIBRARY_PATH=$PWD/.venv/lib nice -n 10 .venv/bin/python scripts/bench_vs_lammps.py
    ... --steps 3000 --states dense dilute --batches 1 4 --dtypes float64 float32
    LD_LIBRARY_PATH=$PWD/.venv/lib nice -n 10 .venv/bin/python scripts/bench_vs_lammps.py --jam
    ... --jam --cases spheres --n 400 --codes jamjax
    .venv/bin/python scripts/bench_vs_lammps.py --smoke           # both halves, tiny; --lammps on adds LAMMPS
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]

RATE = 1e-6  # strain per increment while timing (the paper's)
SMOKE = dict(
    n=64,
    dense_phi=0.45,
    steps=20,
    warmup=5,
    batches=[1],
    dtypes=["float64"],
    kernels=["native"],
    grains=8,
    realizations=1,
    max_steps=300,
    repeats=1,
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=None, help="spheres per packing (default 1000)")
    p.add_argument("--mu", type=float, default=0.2)
    p.add_argument("--steps", type=int, default=None, help="timed increments per measurement (default 2000)")
    p.add_argument("--warmup", type=int, default=None, help="untimed increments first (jamjax: compiles; 200)")
    p.add_argument("--states", nargs="+", choices=("dense", "dilute"), default=["dense", "dilute"])
    p.add_argument("--dense-phi", type=float, default=None, help="packing fraction of the dense state (0.57)")
    p.add_argument("--batches", type=int, nargs="+", default=None, help="jamjax batch sizes (default 1 4)")
    p.add_argument("--dtypes", nargs="+", choices=("float64", "float32"), default=None)
    p.add_argument(
        "--kernels",
        nargs="+",
        choices=("native", "jax"),
        default=None,
        help="jamjax pair kernels to time (step timing; --jam uses the engine's default)",
    )
    p.add_argument(
        "--lammps",
        choices=("auto", "on", "off"),
        default=None,
        help="run the LAMMPS half: auto = when importable (default; off with --smoke)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="rounds of the step timing, each code once per round in turn; the ratio to LAMMPS is the median "
        "of the rounds' ratios (default 5; 1 with --smoke)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="step-timing results (default out/bench_vs_lammps.json)")
    p.add_argument(
        "--smoke",
        action="store_true",
        help="a tiny run of the whole code path: both halves unless --jam (temp outputs, no LAMMPS)",
    )
    j = p.add_argument_group("--jam: time to jam in both codes")
    j.add_argument("--jam", action="store_true", help="run the time-to-jam comparison instead of the step timing")
    j.add_argument("--cases", nargs="+", choices=("spheres", "grains"), default=["spheres", "grains"])
    j.add_argument("--parts", nargs="+", choices=("like", "switch"), default=["like", "switch"])
    p.add_argument(
        "--codes",
        nargs="+",
        choices=("jamjax", "lammps"),
        default=["jamjax", "lammps"],
        help="which codes run (both halves)",
    )
    j.add_argument("--grains", type=int, default=None, help="grains per packing (default 50)")
    j.add_argument("--switch-grains", type=int, default=None, help="grains in the switch comparison (default --grains)")
    j.add_argument("--library", type=Path, default=ROOT / "out" / "lib_rough_0.2.npz")
    j.add_argument("--realizations", type=int, default=None, help="realizations per run (default 2)")
    j.add_argument("--like-rate", type=float, default=None, help="strain cap of the like-for-like runs")
    j.add_argument("--max-steps", type=int, default=None, help="step budget of every jam (default: the protocol's)")
    j.add_argument(
        "--lammps-controller",
        choices=("jamjax", "paper"),
        default="jamjax",
        help="controller rule of the LAMMPS runs (jamjax.lammps.run.PressureController)",
    )
    j.add_argument("--redo", action="store_true", help="rerun selected runs even if stored")
    j.add_argument("--no-progress", action="store_true")
    j.add_argument("--jam-out", type=Path, default=None, help="--jam results (default out/bench_vs_lammps_jam.json)")
    a = p.parse_args(argv)
    full = dict(
        n=1000,
        dense_phi=0.57,
        steps=2000,
        warmup=200,
        batches=[1, 4],
        dtypes=["float64", "float32"],
        kernels=["native", "jax"],
        grains=50,
        realizations=2,
        max_steps=None,
        repeats=5,
    )
    for key, val in (SMOKE if a.smoke else full).items():
        if getattr(a, key) is None:
            setattr(a, key, val)
    if a.lammps is None:
        a.lammps = "off" if a.smoke else "auto"
    tmp = bench.smoke_folder(a.out or a.jam_out, "bench_vs_lammps") if a.smoke else ROOT / "out"
    a.out = a.out or tmp / "bench_vs_lammps.json"
    a.jam_out = a.jam_out or tmp / "bench_vs_lammps_jam.json"
    if a.like_rate is not None and not 0 < a.like_rate <= 1e-2:
        p.error("--like-rate must be in (0, 1e-2]")
    if a.jam and (a.grains < 2 or (a.switch_grains is not None and a.switch_grains < 2) or a.realizations < 1):
        p.error("--grains and --switch-grains must be >= 2 and --realizations >= 1")
    if a.n < 2 or a.steps < 1 or a.warmup < 1 or a.repeats < 1 or any(b < 1 for b in a.batches):
        p.error("--n >= 2, --steps >= 1, --warmup >= 1, --repeats >= 1 and --batches >= 1 are required")
    if a.max_steps is not None and a.max_steps < 1:
        p.error("--max-steps must be >= 1")
    if not (math.isfinite(a.mu) and a.mu >= 0):
        p.error(f"--mu must be finite and >= 0, got {a.mu}")
    if not 0.3 < a.dense_phi < 0.64:
        p.error("--dense-phi must be in (0.3, 0.64)")
    return a


def lammps_module(a):
    """``(module, why_not)``: the LAMMPS module when the run asks for it and it loads."""
    if a.lammps == "off":
        return None, "not requested (--lammps off)"
    from jamjax.lammps.run import lammps_available

    mod, why = lammps_available()
    if mod is None and a.lammps == "on":
        raise SystemExit(f"--lammps on, but LAMMPS is not usable: {why}")
    return mod, why


# ----------------------------------------------------------------------------------------------
# step timing
# ----------------------------------------------------------------------------------------------
def system(a, dtype: str = "float64"):
    from jamjax.engine import System

    return System(n=a.n, mu=a.mu, dtype=dtype)


def make_states(a) -> dict:
    """The starting states by name, each in the format of :func:`jamjax.workflows.bench.compressed_states`."""
    out = {}
    for which in a.states:
        print(f"[{which}] preparing the starting state ...", flush=True)
        if which == "dense":
            out[which] = bench.compressed_states(system(a), a.dense_phi, 1, a.seed)
        else:
            out[which] = bench.inserted_states(system(a), 0.1, 1, a.seed)
        print(f"[{which}] {out[which]['info']}", flush=True)
    return out


def time_jamjax(a, states: dict, which: str, dtype: str, B: int, kernel: str) -> dict:
    import numpy as np

    from jamjax.engine import Engine

    eng = Engine(system(a, dtype), bench.timing_protocol(RATE, dtype), kernel=kernel, chunk=max(a.steps, a.warmup))
    st = bench.state_of(eng, states[which], [0] * B)
    p0 = np.asarray(st.pressure[0]).tolist()
    st, rec = bench.time_increments(eng, st, a.steps, a.warmup)
    return {
        "code": "jamjax",
        "kernel": eng.kernel,
        "state": which,
        "dtype": dtype,
        **rec,
        "dt": eng.dt,
        "p_over_E_start": p0,
        "p_over_E_end": np.asarray(st.pressure[0]).tolist(),
        "phi_end": float(eng.phi(st)[0]),
    }


def time_lammps(lmp_mod, a, states: dict, which: str) -> dict:
    from jamjax.engine import Engine
    from jamjax.lammps.run import sphere_commands, write_sphere_data

    eng = Engine(system(a), bench.timing_protocol(RATE))  # its contact law, time step, drag and skin
    dt = eng.dt
    trate = math.log(1.0 - RATE) / dt  # box *= (1 - RATE) per increment, as jamjax
    with tempfile.TemporaryDirectory() as tmp:
        data = write_sphere_data(Path(tmp) / "state.data", bench.lammps_state(states[which]))
        lmp = lmp_mod.lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
        try:
            for c in sphere_commands(data, eng) + [
                f"fix comp all deform 1 x trate {trate!r} y trate {trate!r} z trate {trate!r} remap x",
                f"timestep {dt!r}",
                "compute pv all pressure NULL virial",
                "thermo_style custom step c_pv[1] c_pv[2] c_pv[3]",
                "thermo 1000000000",
                "run 0",
            ]:
                lmp.command(c)
            from lammps import LMP_STYLE_GLOBAL, LMP_TYPE_VECTOR

            pv = lambda: [float(x) for x in lmp.numpy.extract_compute("pv", LMP_STYLE_GLOBAL, LMP_TYPE_VECTOR)[:3]]  # noqa: E731
            p0 = pv()
            lmp.command(f"run {a.warmup}")
            t0 = time.perf_counter()
            lmp.command(f"run {a.steps} pre yes post no")  # pre no would skip fix deform init: the box jumps back
            wall = time.perf_counter() - t0
            p1 = pv()
            vol = lmp.get_thermo("vol")
            ver = lmp.version()
        finally:
            lmp.close()
    return {
        "code": "lammps",
        "version": ver,
        "state": which,
        "dtype": "float64",
        "B": 1,
        "steps": a.steps,
        "wall_s": wall,
        "dt": dt,
        "us_per_particle_step": 1e6 * wall / (a.steps * a.n),
        "p_over_E_start": p0,
        "p_over_E_end": p1,
        "phi_end": eng.model.solid_volume() / vol,
        "mpi_ranks": 1,
    }


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.jam:
        return main_jam(a)
    main_steps(a)
    return main_jam(a) if a.smoke else 0  # a smoke run covers both halves


def summarize(rows: list[dict]) -> list[dict]:
    """One row per (state, code, kernel, dtype, B) over the rounds: the median cost per particle-step and,
    for jamjax, the median, least and largest of the rounds' ratios to LAMMPS's time in the same round
    (pairing by round cancels the load that a shared machine puts on one round)."""
    import numpy as np

    def key(r):
        return (r["state"], r["code"], r.get("kernel"), r["dtype"], r["B"])

    groups: dict = {}
    for r in rows:
        groups.setdefault(key(r), []).append(r)
    lammps = {(r["state"], r.get("round", 0)): r["us_per_particle_step"] for r in rows if r["code"] == "lammps"}
    out = []
    for rs in groups.values():
        first = rs[0]
        ratios = [
            r["us_per_particle_step"] / lammps[(r["state"], r.get("round", 0))]
            for r in rs
            if (r["state"], r.get("round", 0)) in lammps
        ]
        row = {
            **{f: first.get(f) for f in ("state", "code", "kernel", "dtype", "B", "version")},
            "rounds": len(rs),
            "us_per_particle_step": float(np.median([r["us_per_particle_step"] for r in rs])),
            "us_per_particle_step_rounds": [r["us_per_particle_step"] for r in rs],
            "rebuilds": first.get("rebuilds", "—"),
            "ratio_to_lammps": float(np.median(ratios)) if ratios else None,
            "ratio_min": float(min(ratios)) if ratios else None,
            "ratio_max": float(max(ratios)) if ratios else None,
        }
        out.append(row)
    return out


def main_steps(a) -> None:
    """The step timing: both codes from the same starting states."""
    import numpy as np

    from jamjax.workflows.provenance import machine_info, save_results

    lmp_mod, why = lammps_module(a) if "lammps" in a.codes else (None, "not requested (--codes)")
    if lmp_mod is None:
        print(
            f"LAMMPS not used ({why}).\nInstall it with `.venv/bin/pip install lammps mpich` and run with "
            "LD_LIBRARY_PATH=$PWD/.venv/lib; timing jamjax only.",
            flush=True,
        )
    rows = []
    states = make_states(a)
    for rnd in range(a.repeats):  # rounds: the load of a shared machine falls on every code alike
        for which in a.states:
            if lmp_mod is not None:
                r = dict(time_lammps(lmp_mod, a, states, which), round=rnd)
                rows.append(r)
                print(
                    f"[{which}] round {rnd + 1}/{a.repeats} LAMMPS {r['version']}: {r['us_per_particle_step']:.3f} "
                    f"us/particle-step (p/E start {np.mean(r['p_over_E_start']):.3e})",
                    flush=True,
                )
            for kernel in a.kernels if "jamjax" in a.codes else []:
                for dtype in a.dtypes:
                    for B in a.batches:
                        r = dict(time_jamjax(a, states, which, dtype, B, kernel), round=rnd)
                        rows.append(r)
                        print(
                            f"[{which}] round {rnd + 1}/{a.repeats} jamjax {kernel} {dtype} B={B}: "
                            f"{r['us_per_particle_step']:.3f} us/particle-step (warm-up+compile "
                            f"{r['warmup_incl_compile_s']:.1f} s, {r['rebuilds']} rebuilds, "
                            f"p/E start {np.mean(r['p_over_E_start']):.3e})",
                            flush=True,
                        )
    summary = summarize(rows)
    doc = {
        "machine": machine_info(),
        "n": a.n,
        "mu": a.mu,
        "rate": RATE,
        "steps": a.steps,
        "warmup": a.warmup,
        "repeats": a.repeats,
        "dense_phi": a.dense_phi,
        "states": {k: v["info"] for k, v in states.items()},
        "lammps_error": why,
        "rows": rows,
        "summary": summary,
    }
    save_results(a.out, doc)
    print(
        f"\n{bench.machine_line(doc['machine'])}; n={a.n}, mu={a.mu}, {a.steps} timed increments at {RATE:g} "
        f"strain/increment, {a.repeats} round(s), the codes in turn within each\n"
    )
    print("| state | code | dtype | B | µs/particle-step (per realization, median) | × LAMMPS (median of rounds) "
          "| × LAMMPS, range | rebuilds |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for r in summary:
        ratio = f"{r['ratio_to_lammps']:.2f}" if r["ratio_to_lammps"] is not None else "—"
        spread = f"{r['ratio_min']:.2f}-{r['ratio_max']:.2f}" if r["ratio_to_lammps"] is not None else "—"
        code = f"LAMMPS {r['version']}" if r["code"] == "lammps" else f"jamjax ({r['kernel']} kernel)"
        phi = states[r["state"]]["info"]["phi"][0]
        print(
            f"| {r['state']} (φ={phi:.3f}) | {code} | {r['dtype']} | {r['B']} | "
            f"{r['us_per_particle_step']:.3f} | {ratio} | {spread} | {r.get('rebuilds', '—')} |"
        )
    print(f"\nwrote {a.out}")


# ----------------------------------------------------------------------------------------------
# --jam: time to jam in both codes
# ----------------------------------------------------------------------------------------------
def load_library(a):
    return bench.smoke_library() if a.smoke else bench.rough_library(a.library, 0.2)


def grain_phi_cap(library) -> float:
    """The densest phi_init at which these grains insert at random (bounding spheres filling 0.3)."""
    import numpy as np

    gs = list(library)
    bound = np.mean([4 / 3 * np.pi * (np.max(np.linalg.norm(g.offsets, axis=1)) + 0.5) ** 3 for g in gs])
    vol = np.mean([g.volume for g in gs])
    return float(0.3 * vol / bound)


def run_plan(a, library) -> list[dict]:
    """The runs to do: one dict per (case, part, code) with the protocol and the scene size."""
    from jamjax.engine import Protocol

    plans = []
    for case in a.cases:
        size = a.n if case == "spheres" else a.grains
        for part in a.parts:
            if part == "like":
                pj = pl = bench.quick_protocol(case)
                if a.like_rate is not None:
                    pj = pl = pj.replace(rate=a.like_rate)
                names = ("like-for-like", "like-for-like")
            else:
                pj = Protocol.default_grains() if case == "grains" else Protocol.default()
                pl = Protocol.paper()
                names = ("jamjax default", "paper")
                if case == "grains":
                    size = a.switch_grains or a.grains
            for code, proto, pname in (("jamjax", pj, names[0]), ("lammps", pl, names[1])):
                if a.max_steps is not None:
                    proto = proto.replace(max_steps=a.max_steps)
                note = ""
                if case == "grains" and code == "jamjax":
                    cap = grain_phi_cap(library)
                    if proto.phi_init > cap:
                        note = (
                            f"phi_init {proto.phi_init:g} capped at {cap:.3f}, the densest random "
                            f"insertion of these grains"
                        )
                        proto = proto.replace(phi_init=round(cap, 3))
                plans.append(
                    dict(case=case, part=part, code=code, protocol_name=pname, protocol=proto, size=size, note=note)
                )
    return plans


def run_key(a, plan: dict) -> str:
    ctl = a.lammps_controller if plan["code"] == "lammps" else "jamjax"
    return json.dumps(
        dict(
            case=plan["case"],
            code=plan["code"],
            size=plan["size"],
            mu=a.mu,
            seed=a.seed,
            realizations=a.realizations,
            protocol=dataclasses.asdict(plan["protocol"]),
            controller=ctl,
            smoke=a.smoke,
        ),
        sort_keys=True,
    )


def run_jamjax(a, plan: dict, library) -> dict:
    from jamjax.engine import System, jam
    from jamjax.grains import jam_library

    if plan["case"] == "spheres":
        res = jam(
            System(n=plan["size"], mu=a.mu),
            plan["protocol"],
            realizations=a.realizations,
            seed=a.seed,
            progress=not a.no_progress,
        )
    else:
        res = jam_library(
            library,
            n_grains=plan["size"],
            mu=a.mu,
            realizations=a.realizations,
            seed=a.seed,
            protocol=plan["protocol"],
            progress=not a.no_progress,
        )
    rec = bench.jam_record(res)
    rec["note"] = "wall: all realizations in one vmapped call, compile included"
    return rec


def run_lammps(a, plan: dict, library, partial: list, checkpoint) -> dict:
    """R serial LAMMPS jams; each finished realization goes to ``partial`` and ``checkpoint()`` saves it,
    so an interrupted run resumes at the next realization."""
    from jamjax.engine import System
    from jamjax.lammps import run as lammps_run

    sy = System(n=plan["size"], mu=a.mu)
    for b in range(a.realizations):
        if b < len(partial):
            print(f"  LAMMPS realization {b}: stored, skipped", flush=True)
            continue
        print(f"  LAMMPS realization {b} ...", flush=True)
        kw = dict(seed=a.seed, controller=a.lammps_controller, progress=not a.no_progress)
        if plan["case"] == "spheres":
            r = lammps_run.jam_spheres(sy, plan["protocol"], b, **kw)
        else:
            r = lammps_run.jam_grains(library, sy, plan["protocol"], b, **kw)
        print(
            f"  LAMMPS realization {b}: phi_J {r.phi_J:.4f}, {r.steps:,} steps, {r.wall_s:.0f} s, "
            f"first held at step {r.first_hold_step}, {r.hold_releases} hold releases, {r.reason}",
            flush=True,
        )
        partial.append(r.to_dict())
        checkpoint()
    out = partial[: a.realizations]
    return dict(
        phi_J=[r["phi_J"] for r in out],
        steps=[r["steps"] for r in out],
        wall_s=sum(r["wall_s"] + r["setup_s"] for r in out),
        converged=[r["converged"] for r in out],
        reason=[r["reason"] for r in out],
        pressure_over_E=[r["pressure_over_E"] for r in out],
        ke_per_mass=[r["ke_per_mass"] for r in out],
        dt=out[0]["engine"]["dt"],
        lammps_version=out[0]["lammps_version"],
        n_atoms=out[0]["n_atoms"],
        us_per_atom_step=[r["us_per_atom_step"] for r in out],
        first_hold_step=[r.get("first_hold_step") for r in out],
        phi_at_first_hold=[r.get("phi_at_first_hold") for r in out],
        hold_releases=[r.get("hold_releases") for r in out],
        note="wall: realizations run one after the other on 1 MPI rank, set-up included",
    )


def jam_table(a, plans: list[dict], results) -> str:
    rows = [
        "| case | comparison | code | protocol | phi_J (mean ± std) | jammed | steps (per realization) | "
        "wall (s) | time ratio jamjax / LAMMPS |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    verdicts = []
    for case in a.cases:
        for part in a.parts:
            pair = {p["code"]: p for p in plans if p["case"] == case and p["part"] == part}
            recs = {c: results.get(run_key(a, p)) for c, p in pair.items()}
            ratio = None
            if recs.get("jamjax") and recs.get("lammps"):
                ratio = recs["jamjax"]["wall_s"] / recs["lammps"]["wall_s"]
            for code in ("jamjax", "lammps"):
                p, r = pair.get(code), recs.get(code)
                if p is None:
                    continue
                pr = p["protocol"]
                proto = f"{p['protocol_name']}: φ0 {pr.phi_init:g}, {pr.rate:g}/incr, KE {pr.ke_per_mass:.2g}"
                if code == "lammps":
                    proto += f", {a.lammps_controller} rule"
                label = f"{case} ({p['size']}{' grains' if case == 'grains' else ''})"
                if r is None:
                    rows.append(f"| {label} | {part} | {code} | {proto} | not run | | | | |")
                    continue
                m, sd = bench.mean_std(r["phi_J"])
                rt = ""
                if ratio is not None and code == "jamjax":
                    # a run cut by its step budget makes the ratio a bound, not a measurement
                    jam_ok, lmp_ok = all(recs["jamjax"]["converged"]), all(recs["lammps"]["converged"])
                    rt = (
                        f"**{ratio:.2f}**"
                        if jam_ok and lmp_ok
                        else f"< {ratio:.2f} (LAMMPS not jammed)"
                        if jam_ok
                        else f"> {ratio:.2f} (jamjax not jammed)"
                        if lmp_ok
                        else f"{ratio:.2f} (neither jammed)"
                    )
                name = "jamjax" if code == "jamjax" else f"LAMMPS {r.get('lammps_version', '')}"
                phi = (
                    f"{m:.4f} ± {sd:.4f}"
                    if all(r["converged"])
                    else "not all jammed: "
                    + ", ".join(
                        f"{x:.4f} ({'jammed' if c else 'step budget'})" for x, c in zip(r["phi_J"], r["converged"])
                    )
                )
                rows.append(
                    f"| {label} | {part} | {name} | {proto} | {phi} | "
                    f"{sum(r['converged'])}/{len(r['converged'])} | {', '.join(f'{s:,}' for s in r['steps'])} | "
                    f"{r['wall_s']:.0f} | {rt} |"
                )
            if (
                part == "switch"
                and ratio is not None
                and not (all(recs["jamjax"]["converged"]) and all(recs["lammps"]["converged"]))
            ):
                verdicts.append(
                    f"{case}: goal not assessed: a run did not jam inside its step budget "
                    f"(time ratio {ratio:.3f} is a bound)"
                )
            elif part == "switch" and ratio is not None:
                mj, sj = bench.mean_std(recs["jamjax"]["phi_J"])
                ml, sl = bench.mean_std(recs["lammps"]["phi_J"])
                spread = math.sqrt(sj**2 + sl**2)
                ok = ratio <= 0.5 and abs(mj - ml) <= spread
                verdicts.append(
                    f"{case}: time ratio {ratio:.3f} (goal <= 0.5), phi_J {mj:.4f} vs {ml:.4f} "
                    f"(difference {abs(mj - ml):.4f}, realization spread {spread:.4f}): "
                    f"goal {'met' if ok else 'NOT met'}"
                )
    return "\n".join(rows + [""] + verdicts)


def main_jam(a) -> int:
    codes = set(a.codes)
    if "lammps" in codes:
        mod, why = lammps_module(a)
        if mod is None:
            print(f"LAMMPS not used ({why}); running the jamjax rows only.", flush=True)
            codes.discard("lammps")
    library = load_library(a) if "grains" in a.cases else None
    plans = run_plan(a, library)
    results = bench.ResultsFile(a.jam_out, {"benchmark": "bench_vs_lammps --jam", "format": 2})
    for plan in plans:
        key = run_key(a, plan)
        tag = f"[{plan['case']} / {plan['part']} / {plan['code']} / {plan['protocol_name']}]"
        if plan["code"] not in codes:
            continue
        if key in results and not a.redo:
            print(f"{tag} stored, skipped", flush=True)
            continue
        print(f"{tag} {plan['protocol']} size {plan['size']} ...", flush=True)
        if plan["code"] == "jamjax":
            rec = run_jamjax(a, plan, library)
        else:
            partial = results.doc.setdefault("partial", {}).setdefault(key, [])
            if a.redo:
                partial.clear()
            rec = run_lammps(a, plan, library, partial, results.save)
            results.doc["partial"].pop(key, None)
        rec.update(
            case=plan["case"],
            code=plan["code"],
            protocol_name=plan["protocol_name"],
            protocol=dataclasses.asdict(plan["protocol"]),
            size=plan["size"],
            mu=a.mu,
            seed=a.seed,
            realizations=a.realizations,
            controller=a.lammps_controller if plan["code"] == "lammps" else "jamjax",
            protocol_note=plan["note"],
            affinity_cores=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        )
        results.add(key, rec)
        m, sd = bench.mean_std(rec["phi_J"])
        print(f"{tag} phi_J {m:.4f} +- {sd:.4f}, steps {rec['steps']}, wall {rec['wall_s']:.0f} s", flush=True)
    from jamjax.workflows.provenance import machine_info

    print(f"\n{bench.machine_line(machine_info())}; mu={a.mu}, {a.realizations} realizations, seed {a.seed}\n")
    print(jam_table(a, plans, results))
    for n in sorted({p["note"] for p in plans if p["note"]}):
        print(f"note: {n}")
    print(f"\nwrote {a.jam_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
