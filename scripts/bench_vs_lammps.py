"""Cost per particle-step, jamjax vs LAMMPS, on the same scene (issue 2, "Performance target").

Scene: N = 1000 monodisperse Hertz-history spheres, mu = 0.2, E = 1, nu, gamma_n and the time step
dt taken from :class:`jamjax.engine.config.Scene` (reduced units, which LAMMPS runs as ``units lj`` with
diameter 1 and mass 1). Two starting states, both made by jamjax and handed to LAMMPS through a
data file (positions, velocities, angular velocities):

* ``dense``: a random packing compressed by jamjax (phi_init 0.3, 5e-5 strain per increment)
  until p/E first reaches half the target 1e-5 (phi ~ 0.6, about 5 contacts per sphere);
* ``dilute``: the random insertion at phi = 0.1 the paper starts from.

From each state both codes run ``--steps`` increments while the box shrinks by 1e-6 strain per
increment on every axis (LAMMPS: ``fix deform ... trate``; jamjax: its pressure controller, which
at p << p* compresses at the ``rate`` cap 1e-6). LAMMPS: 1 MPI rank, ``pair_style
gran/hertz/history``, ``fix nve/sphere``, jamjax's background drag as ``fix viscous`` and
``fix viscous/sphere``, the same neighbour skin. jamjax: the compiled chunk
``Engine._chunk_fn`` timed after a warm-up call that compiles it, for B = 1 and B = 4 realizations
(cost per realization), float64 and float32. The jamming stop is disabled for the timing
(``band = 1e-9``) so every increment integrates all realizations.

The reported number is wall time / (steps x N x B) in microseconds. LAMMPS's figure in the issue
(0.18 us, 22 Jul 2025 build, 1 core) is the average over a whole jam from phi = 0.1.

Usage::

    LD_LIBRARY_PATH=$PWD/.venv/lib nice -n 10 .venv/bin/python scripts/bench_vs_lammps.py
    ... --steps 3000 --states dense dilute --batches 1 4 --dtypes float64 float32

Without the ``lammps`` module only the jamjax half runs (exit status 0).

``--jam``: time to jam, side by side (issue 7, item 3)
-----------------------------------------------------
Full isostatic jams of the same scenes in both codes, 2 realizations each (different seeds:
realization b starts from jamjax's insertion ``[seed, b]`` in both codes; jamjax vmaps them, LAMMPS
runs them one after the other on 1 MPI rank). LAMMPS is driven by :mod:`jamjax.lammps.run` with
jamjax's own controller rule ported to Python. Cases:

* ``spheres``: N = ``--n`` (1000) spheres at ``--mu`` (0.2);
* ``grains``: ``--grains`` (50) rigid regular rough grains at d_sp 0.2 (``--library``, built with
  ``jamjax.grains.build_library`` if missing), ``fix rigid/small`` with intra-grain pairs excluded.

Two comparisons per case:

* ``like``: like for like, the same protocol in both codes (spheres: phi_init 0.3, 5e-5 strain per
  increment, KE stop 1e-20; grains: phi_init 0.1, 1e-4, 1e-18, bench_grains' quick preset;
  ``--like-rate`` sets another strain cap for both codes);
* ``switch``: jamjax at its default (``jamjax.engine.config.DEFAULT_PROTOCOL`` for spheres, ``DEFAULT_GRAIN_PROTOCOL``
  for grains; read at run time) against LAMMPS at the
  paper's protocol (phi_init 0.1, 1e-6, ``ReducedUnits().paper_ke_per_mass()``): what a user switching
  tools gets. ``--switch-grains`` sets the grain count of this comparison (default ``--grains``).

Each run (case, code, protocol) is stored in ``--jam-out`` right after it finishes and skipped on a
rerun when a run with the same parameters is stored (``--redo`` runs it again). ``--codes jamjax``
reruns only the jamjax rows (e.g. once the default protocol changes: a new default is a new key).
A markdown table (phi_J mean +- std, steps, wall, time ratio jamjax / LAMMPS) is printed::

    LD_LIBRARY_PATH=$PWD/.venv/lib nice -n 10 .venv/bin/python scripts/bench_vs_lammps.py --jam
    ... --jam --cases spheres --n 400 --codes jamjax
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

N = 1000
MU = 0.2
RATE = 1e-6  # strain per increment while timing (the paper's)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=N)
    p.add_argument("--mu", type=float, default=MU)
    p.add_argument("--steps", type=int, default=2000, help="timed increments per measurement")
    p.add_argument("--warmup", type=int, default=200, help="untimed increments first (jamjax: compiles)")
    p.add_argument("--states", nargs="+", choices=("dense", "dilute"), default=["dense", "dilute"])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    p.add_argument("--dtypes", nargs="+", choices=("float64", "float32"), default=["float64", "float32"])
    p.add_argument(
        "--kernels",
        nargs="+",
        choices=("native", "jax"),
        default=["native", "jax"],
        help="jamjax pair kernels to time (step timing; --jam uses the default, native)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_vs_lammps.json")
    j = p.add_argument_group("--jam: time to jam in both codes")
    j.add_argument("--jam", action="store_true", help="run the time-to-jam comparison instead of the step timing")
    j.add_argument("--cases", nargs="+", choices=("spheres", "grains"), default=["spheres", "grains"])
    j.add_argument("--parts", nargs="+", choices=("like", "switch"), default=["like", "switch"])
    j.add_argument("--codes", nargs="+", choices=("jamjax", "lammps"), default=["jamjax", "lammps"])
    j.add_argument("--grains", type=int, default=50, help="grains per packing")
    j.add_argument("--switch-grains", type=int, default=None, help="grains in the switch comparison (default --grains)")
    j.add_argument("--library", type=Path, default=ROOT / "out" / "lib_rough_0.2.npz")
    j.add_argument("--realizations", type=int, default=2)
    j.add_argument(
        "--like-rate",
        type=float,
        default=None,
        help="strain cap of the like-for-like runs (default: spheres 5e-5, grains 1e-4)",
    )
    j.add_argument(
        "--lammps-controller",
        choices=("jamjax", "paper"),
        default="jamjax",
        help="controller rule of the LAMMPS runs (jamjax.lammps.run.PressureController)",
    )
    j.add_argument("--redo", action="store_true", help="rerun selected runs even if stored")
    j.add_argument("--no-progress", action="store_true")
    j.add_argument("--jam-out", type=Path, default=ROOT / "out" / "bench_vs_lammps_jam.json")
    a = p.parse_args(argv)
    if a.like_rate is not None and not 0 < a.like_rate <= 1e-2:
        p.error("--like-rate must be in (0, 1e-2]")
    if a.jam and (a.grains < 2 or (a.switch_grains is not None and a.switch_grains < 2) or a.realizations < 1):
        p.error("--grains and --switch-grains must be >= 2 and --realizations >= 1")
    if a.n < 2 or a.steps < 1 or a.warmup < 1 or any(b < 1 for b in a.batches):
        p.error("--n >= 2, --steps >= 1, --warmup >= 1 and --batches >= 1 are required")
    if not (math.isfinite(a.mu) and a.mu >= 0):
        p.error(f"--mu must be finite and >= 0, got {a.mu}")
    return a


# ----------------------------------------------------------------------------------------------
# scenes and starting states (jamjax)
# ----------------------------------------------------------------------------------------------
def timing_scene(a, dtype: str, phi_init: float):
    from jamjax.engine.config import FLOAT32_KE_FLOOR, Scene

    # band=1e-9: the box is never held, so no realization stops (and freezes) while timed;
    # gain=1e3: below p* the controller always sits at the rate cap, i.e. a constant 1e-6 strain
    # per increment like LAMMPS's fix deform. Neither changes dt or the per-step work.
    return Scene(
        n=a.n,
        mu=a.mu,
        phi_init=phi_init,
        rate=RATE,
        band=1e-9,
        gain=1e3,
        seed=a.seed,
        dtype=dtype,
        ke_per_mass=FLOAT32_KE_FLOOR if dtype == "float32" else Scene().ke_per_mass,
    )


def make_state(a, which: str) -> dict:
    """Positions (fractional), velocities, angular velocities and box of one starting state (float64)."""
    import jax.numpy as jnp
    import numpy as np

    from jamjax.engine.config import Scene
    from jamjax.engine.engine import Engine

    if which == "dilute":
        eng = Engine(timing_scene(a, "float64", 0.1))
        st = eng.init(1)
        info = {"phi": float(eng.model.solid_volume() / np.prod(np.asarray(st.box[0]))), "prep_steps": 0}
    else:
        sc = Scene(n=a.n, mu=a.mu, phi_init=0.3, rate=5e-5, ke_per_mass=1e-20, seed=a.seed)
        eng = Engine(sc, chunk=500)
        st = eng.init(1)
        k, t0 = 0, time.perf_counter()
        while float(st.pressure[0].mean()) < 0.5 * sc.p_target:
            new, kk = eng._chunk_fn(st, jnp.asarray(k, jnp.int32), jnp.asarray(500, jnp.int32))
            if bool(new.overflow):
                raise RuntimeError("neighbour list overflowed while preparing the dense state")
            st, k = new, int(kk)
            if k > 100_000:
                raise RuntimeError("dense state: p/E did not reach 5e-6 within 100,000 increments")
        info = {
            "phi": float(eng.model.solid_volume() / np.prod(np.asarray(st.box[0]))),
            "prep_steps": k,
            "prep_s": time.perf_counter() - t0,
            "p_over_E": np.asarray(st.pressure[0]).tolist(),
            "contacts_per_particle": 2.0 * int(st.contacts[0]) / a.n,
        }
    d = st.dof
    return {
        "s": np.asarray(d.s[0]),
        "v": np.asarray(d.v[0]),
        "w": np.asarray(d.w[0]) if d.w is not None else np.zeros((a.n, 3)),
        "box": np.asarray(st.box[0]),
        "info": info,
    }


def time_jamjax(a, state: dict, which: str, dtype: str, B: int, kernel: str = "native") -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jamjax.engine.engine import Engine, SphereDof

    sc = timing_scene(a, dtype, 0.1 if which == "dilute" else 0.3)
    eng = Engine(sc, kernel=kernel)
    dt = eng.dtype
    rep = lambda x: jnp.asarray(np.broadcast_to(x, (B,) + x.shape), dt)  # noqa: E731
    dof = SphereDof(rep(state["s"]), rep(state["v"]), rep(state["w"]) if eng.model.rotation else None)
    st = eng.init(B, dof_batch=dof, box_batch=np.broadcast_to(state["box"], (B, 3)))
    p0 = np.asarray(st.pressure[0]).tolist()
    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    t0 = time.perf_counter()
    st, k = eng._chunk_fn(st, i32(0), i32(a.warmup))
    jax.block_until_ready(st)
    compile_s = time.perf_counter() - t0
    r0 = int(st.rebuilds)
    t0 = time.perf_counter()
    st, k2 = eng._chunk_fn(st, k, i32(a.steps))
    jax.block_until_ready(st)
    wall = time.perf_counter() - t0
    steps = int(k2) - int(k)
    if bool(st.overflow) or steps != a.steps:
        raise RuntimeError(f"jamjax timing run invalid: overflow={bool(st.overflow)}, steps {steps}/{a.steps}")
    return {
        "code": "jamjax",
        "kernel": kernel,
        "state": which,
        "dtype": dtype,
        "B": B,
        "steps": steps,
        "wall_s": wall,
        "warmup_incl_compile_s": compile_s,
        "rebuilds": int(st.rebuilds) - r0,
        "neighbor_capacity": int(st.nbrs.idx.shape[-1]),
        "dt": eng.dt,
        "us_per_particle_step": 1e6 * wall / (steps * a.n * B),
        "p_over_E_start": p0,
        "p_over_E_end": np.asarray(st.pressure[0]).tolist(),
        "phi_end": float(eng.model.solid_volume() / np.prod(np.asarray(st.box[0]))),
    }


# ----------------------------------------------------------------------------------------------
# LAMMPS
# ----------------------------------------------------------------------------------------------
def time_lammps(lmp_mod, a, state: dict, which: str) -> dict:
    from jamjax.engine.engine import Engine
    from jamjax.lammps.run import sphere_commands, write_sphere_data

    eng = Engine(timing_scene(a, "float64", 0.1 if which == "dilute" else 0.3))
    dt = eng.dt
    trate = math.log(1.0 - RATE) / dt  # box *= (1 - RATE) per increment, as jamjax
    with tempfile.TemporaryDirectory() as tmp:
        data = write_sphere_data(Path(tmp) / "state.data", state)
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


# ----------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    a = parse_args(argv)
    if a.jam:
        return main_jam(a)
    import numpy as np

    from jamjax.lammps.run import lammps_available
    from jamjax.workflows.provenance import machine_info

    lmp_mod, why = lammps_available()
    if lmp_mod is None:
        print(
            f"LAMMPS python module not importable ({why}).\n"
            "Install it with `.venv/bin/pip install lammps mpich` and run with "
            "LD_LIBRARY_PATH=$PWD/.venv/lib; timing jamjax only.",
            flush=True,
        )
    rows, states = [], {}
    for which in a.states:
        print(f"[{which}] preparing the starting state ...", flush=True)
        states[which] = make_state(a, which)
        print(f"[{which}] phi = {states[which]['info']['phi']:.4f}  {states[which]['info']}", flush=True)
        if lmp_mod is not None:
            r = time_lammps(lmp_mod, a, states[which], which)
            rows.append(r)
            print(
                f"[{which}] LAMMPS {r['version']}: {r['us_per_particle_step']:.3f} us/particle-step "
                f"(p/E start {np.mean(r['p_over_E_start']):.3e})",
                flush=True,
            )
        for kernel in a.kernels:
            for dtype in a.dtypes:
                for B in a.batches:
                    r = time_jamjax(a, states[which], which, dtype, B, kernel)
                    rows.append(r)
                    print(
                        f"[{which}] jamjax {kernel} {dtype} B={B}: {r['us_per_particle_step']:.3f} us/particle-step "
                        f"(warm-up+compile {r['warmup_incl_compile_s']:.1f} s, {r['rebuilds']} rebuilds, "
                        f"p/E start {np.mean(r['p_over_E_start']):.3e})",
                        flush=True,
                    )
    ref = {r["state"]: r["us_per_particle_step"] for r in rows if r["code"] == "lammps"}
    for r in rows:
        r["ratio_to_lammps"] = r["us_per_particle_step"] / ref[r["state"]] if r["state"] in ref else None
    doc = {
        "machine": machine_info(),
        "n": a.n,
        "mu": a.mu,
        "rate": RATE,
        "steps": a.steps,
        "warmup": a.warmup,
        "states": {k: v["info"] for k, v in states.items()},
        "lammps_error": why,
        "issue_reference_lammps_us_per_particle_step": 0.18,
        "rows": rows,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=1))
    m = doc["machine"]
    print(
        f"\n{m['date'][:10]}, {m['cpu_model']}, {m['cores']} cores, jax {m['jax_version']}; "
        f"n={a.n}, mu={a.mu}, {a.steps} timed increments at {RATE:g} strain/increment\n"
    )
    print("| state | code | dtype | B | µs/particle-step (per realization) | × LAMMPS | rebuilds |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{r['ratio_to_lammps']:.2f}" if r["ratio_to_lammps"] is not None else "—"
        code = f"LAMMPS {r['version']}" if r["code"] == "lammps" else f"jamjax ({r['kernel']} kernel)"
        print(
            f"| {r['state']} (φ={states[r['state']]['info']['phi']:.3f}) | {code} | {r['dtype']} | {r['B']} | "
            f"{r['us_per_particle_step']:.3f} | {ratio} | {r.get('rebuilds', '—')} |"
        )
    print(f"\nwrote {a.out}")
    return 0


# ----------------------------------------------------------------------------------------------
# --jam: time to jam in both codes
# ----------------------------------------------------------------------------------------------
LIKE = {
    "spheres": dict(phi_init=0.3, rate=5e-5, ke_per_mass=1e-20),
    "grains": dict(phi_init=0.1, rate=1e-4, ke_per_mass=1e-18, max_steps=300_000),
}


def paper_protocol() -> dict:
    from jamjax.engine.units import ReducedUnits

    return dict(phi_init=0.1, rate=1e-6, ke_per_mass=ReducedUnits().paper_ke_per_mass())


def default_protocol(case: str) -> dict:
    """jamjax's default protocol for ``case``, read now (never hard-coded here): spheres
    ``DEFAULT_PROTOCOL``, grains ``DEFAULT_GRAIN_PROTOCOL`` (what ``jamjax jam --library`` runs)."""
    from jamjax.engine.config import DEFAULT_GRAIN_PROTOCOL, DEFAULT_PROTOCOL

    return dict(DEFAULT_GRAIN_PROTOCOL if case == "grains" else DEFAULT_PROTOCOL)


def load_library(path: Path):
    from jamjax.grains import GrainLibrary, build_library

    if path.exists():
        return GrainLibrary.load(path)
    print(f"building the grain library {path} (regular rough sphere, d_sp 0.2) ...", flush=True)
    lib = build_library(1, "sphere", 0.2, "rough", seed=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    lib.save(path)
    return lib


def grain_phi_cap(library) -> float:
    """The densest phi_init at which these grains insert at random (bounding spheres filling 0.3)."""
    import numpy as np

    gs = list(library)
    bound = np.mean([4 / 3 * np.pi * (np.max(np.linalg.norm(g.offsets, axis=1)) + 0.5) ** 3 for g in gs])
    vol = np.mean([g.volume for g in gs])
    return float(0.3 * vol / bound)


def run_plan(a, library) -> list[dict]:
    """The runs to do: one dict per (case, part, code) with the protocol and the scene size."""
    plans = []
    for case in a.cases:
        size = a.n if case == "spheres" else a.grains
        for part in a.parts:
            if part == "like":
                pj = pl = dict(LIKE[case], **({} if a.like_rate is None else {"rate": a.like_rate}))
                names = ("like-for-like", "like-for-like")
            else:
                pj, pl = default_protocol(case), paper_protocol()
                names = ("jamjax default", "paper")
                if case == "grains":
                    size = a.switch_grains or a.grains
            for code, proto, pname in (("jamjax", pj, names[0]), ("lammps", pl, names[1])):
                proto = dict(proto)
                note = ""
                if case == "grains" and code == "jamjax" and library is not None:
                    cap = grain_phi_cap(library)
                    if proto["phi_init"] > cap:
                        note = (
                            f"phi_init {proto['phi_init']:g} capped at {cap:.3f}, the densest random "
                            f"insertion of these grains"
                        )
                        proto["phi_init"] = round(cap, 3)
                plans.append(
                    dict(case=case, part=part, code=code, protocol_name=pname, protocol=proto, size=size, note=note)
                )
    return plans


def run_key(a, plan: dict) -> str:
    import json as _json

    ctl = a.lammps_controller if plan["code"] == "lammps" else "jamjax"
    return _json.dumps(
        dict(
            case=plan["case"],
            code=plan["code"],
            size=plan["size"],
            mu=a.mu,
            seed=a.seed,
            realizations=a.realizations,
            protocol=plan["protocol"],
            controller=ctl,
        ),
        sort_keys=True,
    )


def scene_for(a, plan: dict):
    from jamjax.engine.config import Scene

    return Scene(n=plan["size"], mu=a.mu, seed=a.seed, **plan["protocol"])


def run_jamjax(a, plan: dict, library) -> dict:
    sc = scene_for(a, plan)
    if plan["case"] == "spheres":
        from jamjax.engine.engine import jam

        res = jam(sc, realizations=a.realizations, progress=not a.no_progress)
    else:
        from jamjax.engine.clumps import jam_library

        kw = {k: v for k, v in plan["protocol"].items()}
        res = jam_library(
            library,
            n_grains=plan["size"],
            mu=a.mu,
            realizations=a.realizations,
            seed=a.seed,
            progress=not a.no_progress,
            **kw,
        )
    d = res.to_dict()
    return dict(
        phi_J=d["phi_J"],
        steps=d["steps"],
        wall_s=d["wall_s"],
        converged=d["converged"],
        reason=d["reason"],
        pressure_over_E=d["pressure_over_E"],
        ke_per_mass=d["ke_per_mass"],
        dt=d["scene"]["dt"],
        note="wall: all realizations in one vmapped call, compile included",
    )


def run_lammps(a, plan: dict, library, partial: list, checkpoint) -> dict:
    """R serial LAMMPS jams; each finished realization goes to ``partial`` and ``checkpoint()`` saves it,
    so an interrupted run resumes at the next realization."""
    from jamjax.lammps import run as lammps_run

    sc = scene_for(a, plan)
    for b in range(a.realizations):
        if b < len(partial):
            print(f"  LAMMPS realization {b}: stored, skipped", flush=True)
            continue
        print(f"  LAMMPS realization {b} ...", flush=True)
        if plan["case"] == "spheres":
            r = lammps_run.jam_spheres(sc, b, controller=a.lammps_controller, progress=not a.no_progress)
        else:
            r = lammps_run.jam_grains(library, sc, b, controller=a.lammps_controller, progress=not a.no_progress)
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
        dt=out[0]["scene"]["dt"],
        lammps_version=out[0]["lammps_version"],
        n_atoms=out[0]["n_atoms"],
        us_per_atom_step=[r["us_per_atom_step"] for r in out],
        first_hold_step=[r.get("first_hold_step") for r in out],
        phi_at_first_hold=[r.get("phi_at_first_hold") for r in out],
        hold_releases=[r.get("hold_releases") for r in out],
        note="wall: realizations run one after the other on 1 MPI rank, set-up included",
    )


def _stats(phi: list) -> tuple[float, float]:
    import numpy as np

    return float(np.mean(phi)), float(np.std(phi, ddof=1)) if len(phi) > 1 else 0.0


def jam_table(a, plans: list[dict], store: dict) -> str:
    import math as _m

    rows = [
        "| case | comparison | code | protocol | phi_J (mean ± std) | jammed | steps (per realization) | "
        "wall (s) | time ratio jamjax / LAMMPS |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    verdicts = []
    for case in a.cases:
        for part in a.parts:
            pair = {p["code"]: p for p in plans if p["case"] == case and p["part"] == part}
            recs = {c: store.get(run_key(a, p)) for c, p in pair.items()}
            ratio = None
            if recs.get("jamjax") and recs.get("lammps"):
                ratio = recs["jamjax"]["wall_s"] / recs["lammps"]["wall_s"]
            for code in ("jamjax", "lammps"):
                p, r = pair.get(code), recs.get(code)
                if p is None:
                    continue
                pr = p["protocol"]
                proto = f"{p['protocol_name']}: φ0 {pr['phi_init']:g}, {pr['rate']:g}/incr, KE {pr['ke_per_mass']:.2g}"
                if code == "lammps":
                    proto += f", {a.lammps_controller} rule"
                label = f"{case} ({p['size']}{' grains' if case == 'grains' else ''})"
                if r is None:
                    rows.append(f"| {label} | {part} | {code} | {proto} | not run | | | | |")
                    continue
                m, sd = _stats(r["phi_J"])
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
                mj, sj = _stats(recs["jamjax"]["phi_J"])
                ml, sl = _stats(recs["lammps"]["phi_J"])
                spread = _m.sqrt(sj**2 + sl**2)
                ok = ratio <= 0.5 and abs(mj - ml) <= spread
                verdicts.append(
                    f"{case}: time ratio {ratio:.3f} (goal <= 0.5), phi_J {mj:.4f} vs {ml:.4f} "
                    f"(difference {abs(mj - ml):.4f}, realization spread {spread:.4f}): "
                    f"goal {'met' if ok else 'NOT met'}"
                )
    return "\n".join(rows + [""] + verdicts)


def main_jam(a) -> int:
    from jamjax.workflows.provenance import machine_info, save_results

    codes = set(a.codes)
    if "lammps" in codes:
        from jamjax.lammps.run import lammps_available

        mod, why = lammps_available()
        if mod is None:
            print(f"LAMMPS not usable ({why}); running the jamjax rows only.", flush=True)
            codes.discard("lammps")
    library = load_library(a.library) if "grains" in a.cases else None
    plans = run_plan(a, library)
    doc = json.loads(a.jam_out.read_text()) if a.jam_out.exists() else {"runs": {}}
    store = doc["runs"]
    for plan in plans:
        key = run_key(a, plan)
        tag = f"[{plan['case']} / {plan['part']} / {plan['code']} / {plan['protocol_name']}]"
        if plan["code"] not in codes:
            continue
        if key in store and not a.redo:
            print(f"{tag} stored, skipped", flush=True)
            continue
        # the switch comparison's jamjax run may equal a stored like-for-like one (same scene): reuse it
        print(f"{tag} {plan['protocol']} size {plan['size']} ...", flush=True)
        if plan["code"] == "jamjax":
            rec = run_jamjax(a, plan, library)
        else:
            partial = doc.setdefault("partial", {}).setdefault(key, [])
            if a.redo:
                partial.clear()
            rec = run_lammps(a, plan, library, partial, lambda: save_results(a.jam_out, doc))
            doc["partial"].pop(key, None)
        rec.update(
            case=plan["case"],
            code=plan["code"],
            protocol_name=plan["protocol_name"],
            protocol=plan["protocol"],
            size=plan["size"],
            mu=a.mu,
            seed=a.seed,
            realizations=a.realizations,
            controller=a.lammps_controller if plan["code"] == "lammps" else "jamjax",
            protocol_note=plan["note"],
            machine=machine_info(),
            affinity_cores=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        )
        store[key] = rec
        save_results(a.jam_out, doc)
        m, sd = _stats(rec["phi_J"])
        print(f"{tag} phi_J {m:.4f} +- {sd:.4f}, steps {rec['steps']}, wall {rec['wall_s']:.0f} s", flush=True)
    mi = machine_info()
    print(
        f"\n{mi['date'][:10]}, {mi['cpu_model']}, {mi['cores']} cores (load {mi['load_avg_1min']}), "
        f"jax {mi['jax_version']}; mu={a.mu}, {a.realizations} realizations, seed {a.seed}\n"
    )
    print(jam_table(a, plans, store))
    notes = sorted({p["note"] for p in plans if p["note"]})
    for n in notes:
        print(f"note: {n}")
    print(f"\nwrote {a.jam_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
