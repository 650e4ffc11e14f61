#!/usr/bin/env python
"""Throughput of the pure-JAX law on an accelerator: particle-steps per second summed over a batch.

    .venv/bin/python scripts/bench_gpu.py --out out/bench_gpu.json          # on a GPU machine
    .venv/bin/python scripts/bench_gpu.py --smoke --out /tmp/gpu_smoke.json   # the code path, anywhere

For N frictional spheres (mu = 0.2) in a dense, not yet jammed state, it times a fixed number of
increments at each batch size B and dtype (float32 and float64), with the pure-JAX pair law (the native
kernel is a CPU custom call), after a warm-up that compiles; then it jams the default scene
(``System()``, ``Protocol.default()``) on B = 64 lanes with lane refill and reports jammed packings
per hour. The JSON records the device and the machine (``machine_info``); results are written after
each case, and a rerun skips the cases already stored (``--fresh`` to redo them). The whole default
run is sized to a few minutes on one GPU; on a CPU it is slow (use ``--smoke``).
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from pathlib import Path

import jax

from jamjax.engine import Engine, Protocol, System
from jamjax.engine.engine import run_jobs_on
from jamjax.workflows import bench


def _device() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": getattr(d, "device_kind", "?"), "count": jax.device_count()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1000, help="spheres per realization")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 256], help="batch sizes B")
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument("--steps", type=int, default=2000, help="timed increments per call")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per case (the fastest is kept)")
    ap.add_argument("--jam-lanes", type=int, default=64, help="lanes of the full default jam (0: skip it)")
    ap.add_argument("--jam-jobs", type=int, default=96, help="realizations jammed on those lanes (refill)")
    ap.add_argument("--out", default="out/bench_gpu.json")
    ap.add_argument("--fresh", action="store_true", help="discard stored records")
    ap.add_argument("--smoke", action="store_true", help="tiny everything: checks the code path in seconds")
    a = ap.parse_args(argv)
    if a.smoke:  # every loop once: one dtype (the first given), one batch size
        a.n, a.batches, a.steps, a.repeats, a.jam_lanes, a.jam_jobs = 64, [2], 50, 1, 2, 3
        a.dtypes = a.dtypes[:1]
    setup = {"n": a.n, "steps": a.steps, "kernel": "jax", "device": _device(), "smoke": a.smoke}
    store = bench.ResultsFile(Path(a.out), setup, a.fresh)
    for dtype in a.dtypes:
        system = System(n=a.n, mu=0.2, dtype=dtype)
        n_states = min(8, max(a.batches))  # a batch repeats a few distinct dense packings
        states = bench.compressed_states(system, 0.57 if not a.smoke else 0.45, n_states, kernel="jax")
        for B in a.batches:
            key = f"{dtype}/B={B}"
            if key in store:
                continue
            eng = Engine(system, bench.timing_protocol(dtype=dtype), kernel="jax", chunk=a.steps)
            run = bench.TimedRun(eng, bench.state_of(eng, states, [k % n_states for k in range(B)]), warmup=a.steps)
            for _ in range(a.repeats):
                run.timed(a.steps)
            rec = run.record()
            best = rec["wall_s"]
            rec.update(dtype=dtype, B=B, particle_steps_per_s=a.n * B * a.steps / best)
            store.add(key, rec)
            print(f"{key}: {rec['particle_steps_per_s']:.3g} particle-steps/s")
    if a.jam_lanes:
        key = f"jam/n=400/lanes={a.jam_lanes}/jobs={a.jam_jobs}"
        if key not in store:
            system = System() if not a.smoke else System(n=64)
            protocol = Protocol.default() if not a.smoke else bench.fast_protocol(max_steps=500)
            factory = partial(Engine, system, protocol, kernel="jax")
            t0 = time.perf_counter()
            (res,) = run_jobs_on(factory, [(None, r) for r in range(a.jam_jobs)], 0, a.jam_lanes, workers=1)
            wall = time.perf_counter() - t0
            store.add(key, {**bench.jam_record(res), "lanes": a.jam_lanes, "jobs": a.jam_jobs,
                            "jammed_per_hour": 3600.0 * sum(res.converged) / wall})  # fmt: skip
            print(f"{key}: {sum(res.converged)}/{a.jam_jobs} jammed in {wall:.0f} s")
    store.save()
    print(f"wrote {store.path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
