"""Cost per particle-step, jamjax vs LAMMPS, on the same scene (issue 2, "Performance target").

Scene: N = 1000 monodisperse Hertz-history spheres, mu = 0.2, E = 1, nu, gamma_n and the time step
dt taken from :class:`jamjax.scene.Scene` (reduced units, which LAMMPS runs as ``units lj`` with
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
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_vs_lammps.json")
    a = p.parse_args(argv)
    if a.n < 2 or a.steps < 1 or a.warmup < 1 or any(b < 1 for b in a.batches):
        p.error("--n >= 2, --steps >= 1, --warmup >= 1 and --batches >= 1 are required")
    if not (math.isfinite(a.mu) and a.mu >= 0):
        p.error(f"--mu must be finite and >= 0, got {a.mu}")
    return a


# ----------------------------------------------------------------------------------------------
# scenes and starting states (jamjax)
# ----------------------------------------------------------------------------------------------
def timing_scene(a, dtype: str, phi_init: float):
    from jamjax.scene import Scene

    # band=1e-9: the box is never held, so no realization stops (and freezes) while timed;
    # gain=1e3: below p* the controller always sits at the rate cap, i.e. a constant 1e-6 strain
    # per increment like LAMMPS's fix deform. Neither changes dt or the per-step work.
    return Scene(n=a.n, mu=a.mu, phi_init=phi_init, rate=RATE, band=1e-9, gain=1e3, seed=a.seed, dtype=dtype,
                 ke_per_mass=1e-16 if dtype == "float32" else Scene().ke_per_mass)


def make_state(a, which: str) -> dict:
    """Positions (fractional), velocities, angular velocities and box of one starting state (float64)."""
    import jax.numpy as jnp
    import numpy as np

    from jamjax.compress import Engine
    from jamjax.scene import Scene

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
        info = {"phi": float(eng.model.solid_volume() / np.prod(np.asarray(st.box[0]))), "prep_steps": k,
                "prep_s": time.perf_counter() - t0, "p_over_E": np.asarray(st.pressure[0]).tolist(),
                "contacts_per_particle": 2.0 * int(st.contacts[0]) / a.n}
    d = st.dof
    return {"s": np.asarray(d.s[0]), "v": np.asarray(d.v[0]),
            "w": np.asarray(d.w[0]) if d.w is not None else np.zeros((a.n, 3)),
            "box": np.asarray(st.box[0]), "info": info}


def time_jamjax(a, state: dict, which: str, dtype: str, B: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jamjax.compress import Engine, SphereDof

    sc = timing_scene(a, dtype, 0.1 if which == "dilute" else 0.3)
    eng = Engine(sc)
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
    return {"code": "jamjax", "state": which, "dtype": dtype, "B": B, "steps": steps, "wall_s": wall,
            "warmup_incl_compile_s": compile_s, "rebuilds": int(st.rebuilds) - r0,
            "neighbor_capacity": int(st.nbrs.idx.shape[-1]), "dt": eng.dt,
            "us_per_particle_step": 1e6 * wall / (steps * a.n * B),
            "p_over_E_start": p0, "p_over_E_end": np.asarray(st.pressure[0]).tolist(),
            "phi_end": float(eng.model.solid_volume() / np.prod(np.asarray(st.box[0])))}


# ----------------------------------------------------------------------------------------------
# LAMMPS
# ----------------------------------------------------------------------------------------------
def lammps_available():
    """The ``lammps`` module if an instance can be created, else ``(None, why)``.

    ``import lammps`` succeeds even when its shared libraries (libmpi) cannot be loaded; that only
    shows when an instance is made, hence the probe.
    """
    try:
        import lammps

        lammps.lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"]).close()
    except Exception as exc:  # ImportError, or OSError from a missing liblammps / libmpi
        return None, f"{type(exc).__name__}: {exc}"
    return lammps, None


def write_data(path: Path, state: dict) -> None:
    """LAMMPS data file, atom_style sphere, diameter 1 and mass 1 (density 6/pi), box [0, L)."""
    import numpy as np

    L = [float(v) for v in state["box"]]
    x = np.asarray(state["s"], float) * np.asarray(L)
    n = x.shape[0]
    rho = 6.0 / math.pi
    lines = ["jamjax state for bench_vs_lammps (units lj = jamjax reduced units)", "", f"{n} atoms",
             "1 atom types", "", f"0 {L[0]:.17g} xlo xhi", f"0 {L[1]:.17g} ylo yhi", f"0 {L[2]:.17g} zlo zhi", "",
             "Atoms # sphere", ""]
    g = lambda row: " ".join(f"{float(c):.17g}" for c in row)  # noqa: E731
    lines += [f"{i + 1} 1 1.0 {rho:.17g} {g(p)}" for i, p in enumerate(x)]
    lines += ["", "Velocities", ""]
    lines += [f"{i + 1} {g(v)} {g(w)}" for i, (v, w) in enumerate(zip(state["v"], state["w"]))]
    assert np.all(np.isfinite(x))
    path.write_text("\n".join(lines) + "\n")


def time_lammps(lmp_mod, a, state: dict, which: str) -> dict:
    from jamjax.compress import Engine

    eng = Engine(timing_scene(a, "float64", 0.1 if which == "dilute" else 0.3))
    law, dt, sc = eng.law, eng.dt, eng.scene
    trate = math.log(1.0 - RATE) / dt  # box *= (1 - RATE) per increment, as jamjax
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "state.data"
        write_data(data, state)
        lmp = lmp_mod.lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
        try:
            for c in ["units lj", "atom_style sphere", "dimension 3", "boundary p p p", "comm_modify vel yes",
                      f"read_data {data}",
                      f"pair_style gran/hertz/history {law.kn!r} {law.kt!r} {law.gamma_n!r} {law.gamma_t!r} "
                      f"{law.mu!r} 1",
                      "pair_coeff * *", f"neighbor {sc.skin!r} bin", "neigh_modify delay 0 every 1 check yes",
                      "fix integ all nve/sphere",
                      # jamjax's background drag (mass 1, inertia 0.1): f -= m v/tau, torque -= I w/tau
                      f"fix drag all viscous {1.0 / eng.tau_drag!r}",
                      f"fix dragw all viscous/sphere {0.4 * 0.25 / eng.tau_drag!r}",
                      f"fix comp all deform 1 x trate {trate!r} y trate {trate!r} z trate {trate!r} remap x",
                      f"timestep {dt!r}", "compute pv all pressure NULL virial",
                      "thermo_style custom step c_pv[1] c_pv[2] c_pv[3]", "thermo 1000000000",
                      "run 0"]:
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
    return {"code": "lammps", "version": ver, "state": which, "dtype": "float64", "B": 1, "steps": a.steps,
            "wall_s": wall, "dt": dt, "us_per_particle_step": 1e6 * wall / (a.steps * a.n),
            "p_over_E_start": p0, "p_over_E_end": p1, "phi_end": eng.model.solid_volume() / vol,
            "mpi_ranks": 1}


# ----------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    a = parse_args(argv)
    import numpy as np

    from jamjax.provenance import machine_info

    lmp_mod, why = lammps_available()
    if lmp_mod is None:
        print(f"LAMMPS python module not importable ({why}).\n"
              "Install it with `.venv/bin/pip install lammps mpich` and run with "
              "LD_LIBRARY_PATH=$PWD/.venv/lib; timing jamjax only.", flush=True)
    rows, states = [], {}
    for which in a.states:
        print(f"[{which}] preparing the starting state ...", flush=True)
        states[which] = make_state(a, which)
        print(f"[{which}] phi = {states[which]['info']['phi']:.4f}  {states[which]['info']}", flush=True)
        if lmp_mod is not None:
            r = time_lammps(lmp_mod, a, states[which], which)
            rows.append(r)
            print(f"[{which}] LAMMPS {r['version']}: {r['us_per_particle_step']:.3f} us/particle-step "
                  f"(p/E start {np.mean(r['p_over_E_start']):.3e})", flush=True)
        for dtype in a.dtypes:
            for B in a.batches:
                r = time_jamjax(a, states[which], which, dtype, B)
                rows.append(r)
                print(f"[{which}] jamjax {dtype} B={B}: {r['us_per_particle_step']:.3f} us/particle-step "
                      f"(warm-up+compile {r['warmup_incl_compile_s']:.1f} s, {r['rebuilds']} rebuilds, "
                      f"p/E start {np.mean(r['p_over_E_start']):.3e})", flush=True)
    ref = {r["state"]: r["us_per_particle_step"] for r in rows if r["code"] == "lammps"}
    for r in rows:
        r["ratio_to_lammps"] = r["us_per_particle_step"] / ref[r["state"]] if r["state"] in ref else None
    doc = {"machine": machine_info(), "n": a.n, "mu": a.mu, "rate": RATE, "steps": a.steps, "warmup": a.warmup,
           "states": {k: v["info"] for k, v in states.items()}, "lammps_error": why,
           "issue_reference_lammps_us_per_particle_step": 0.18, "rows": rows}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=1))
    m = doc["machine"]
    print(f"\n{m['date'][:10]}, {m['cpu_model']}, {m['cores']} cores, jax {m['jax_version']}; "
          f"n={a.n}, mu={a.mu}, {a.steps} timed increments at {RATE:g} strain/increment\n")
    print("| state | code | dtype | B | µs/particle-step (per realization) | × LAMMPS | rebuilds |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{r['ratio_to_lammps']:.2f}" if r["ratio_to_lammps"] is not None else "—"
        code = f"LAMMPS {r['version']}" if r["code"] == "lammps" else "jamjax"
        print(f"| {r['state']} (φ={states[r['state']]['info']['phi']:.3f}) | {code} | {r['dtype']} | {r['B']} | "
              f"{r['us_per_particle_step']:.3f} | {ratio} | {r.get('rebuilds', '—')} |")
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
