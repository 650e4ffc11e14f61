"""The kinetic-energy floor of float32 against float64 on a small packing held at the target pressure.

64 frictional spheres (mu 0.2) are compressed with a fast protocol
(:func:`jamjax.workflows.bench.fast_protocol`) in each dtype, with the kinetic-energy stop
removed: the engine is built with the float32 stop (:data:`jamjax.engine.FLOAT32_KE_FLOOR`, the lowest
it accepts for float32) and the state's traced stop (``JamState.params.ke_stop``) is then set to zero,
so the run never ends on KE. After every chunk in which the box is held at p*, the kinetic energy per
unit mass is recorded; its minimum is the floor that round-off leaves. The guard
``FLOAT32_KE_FLOOR`` in :mod:`jamjax.engine.config` is set from this measurement, with a margin.

Writes ``--out`` (JSON: the machine, the protocol and one row per dtype) and prints one line per dtype.
Results: docs/reports/accuracy.md.

    nice -n 10 .venv/bin/python scripts/float32_floor.py
    .venv/bin/python scripts/float32_floor.py --smoke          # a few hundred increments, temp --out
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--max-steps", type=int, default=None, help="increments per dtype (default 40,000)")
    p.add_argument("--chunk", type=int, default=None, help="increments between KE reads (default 2,000)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="default out/float32_floor.json")
    p.add_argument("--smoke", action="store_true", help="a few hundred increments per dtype (temp --out)")
    a = p.parse_args(argv)
    if a.smoke:
        a.max_steps, a.chunk = a.max_steps or 400, a.chunk or 200
        a.out = a.out or bench.smoke_folder(None, "float32_floor") / "float32_floor.json"
    a.max_steps, a.chunk = a.max_steps or 40_000, a.chunk or 2000
    a.out = a.out or ROOT / "out" / "float32_floor.json"
    if a.max_steps < 1 or a.chunk < 1:
        p.error("--max-steps and --chunk must be >= 1")
    return a


def floor_protocol(max_steps: int):
    from jamjax.engine import FLOAT32_KE_FLOOR

    return bench.fast_protocol(ke_per_mass=FLOAT32_KE_FLOOR, max_steps=max_steps)


def measure(dtype: str, a: argparse.Namespace) -> dict:
    import jax.numpy as jnp

    from jamjax.engine import Engine, System

    eng = Engine(System(n=64, mu=0.2, dtype=dtype), floor_protocol(a.max_steps), chunk=a.chunk)
    st = eng.init(1, seed=a.seed)
    st = dataclasses.replace(st, params=dataclasses.replace(st.params, ke_stop=jnp.zeros_like(st.params.ke_stop)))
    mass = eng.model.total_mass()
    kes: list[float] = []

    def held(k, s):
        if bool(s.hold[0]):
            kes.append(float(s.ke[0]) / mass)

    st, steps, _ = eng.advance(st, a.max_steps, callback=held)
    return {
        "dtype": dtype,
        "steps": steps,
        "held_chunks": len(kes),
        "ke_per_mass_held_min": min(kes) if kes else None,
        "ke_per_mass_held_last": kes[-1] if kes else None,
        "phi": float(eng.phi(st)[0]),
        "kernel": eng.kernel,
    }


def main(argv=None) -> int:
    a = parse_args(argv)
    from jamjax.workflows.provenance import machine_info, save_results

    rows = []
    for dtype in ("float32", "float64"):
        r = measure(dtype, a)
        rows.append(r)
        held = (
            f"KE/mass while held: min {r['ke_per_mass_held_min']:.2e}, last {r['ke_per_mass_held_last']:.2e}"
            if r["held_chunks"]
            else "never held"
        )
        print(f"{dtype}: {r['held_chunks']} held chunks, {held}, phi {r['phi']:.4f} after {r['steps']:,} increments")
    doc = {
        "machine": machine_info(),
        "protocol": dataclasses.asdict(floor_protocol(a.max_steps)),
        "system": {"n": 64, "mu": 0.2},
        "seed": a.seed,
        "chunk": a.chunk,
        "rows": rows,
    }
    save_results(a.out, doc)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
