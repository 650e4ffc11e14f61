"""Measure the kinetic-energy floor of float32 vs float64 on a small held packing (README \"Numerics\")."""

import jamjax.engine.config as S

S.FLOAT32_KE_FLOOR = 0.0  # measure below the guard
from jamjax.engine.config import Scene
from jamjax.engine.engine import Engine

for dt in ("float32", "float64"):
    sc = Scene(n=64, mu=0.2, phi_init=0.3, rate=5e-4, gain=3e-5, ke_per_mass=1e-40, max_steps=40000, seed=1, dtype=dt)
    eng = Engine(sc, chunk=2000)
    kes = []

    def cb(k, st, kes=kes, eng=eng):
        if bool(st.hold[0]):
            kes.append(float(st.ke[0]) / eng.model.total_mass)

    res, st = eng.run(1, callback=cb)
    print(
        dt,
        "held chunks",
        len(kes),
        f"KE/mass while held: min {min(kes):.2e} last {kes[-1]:.2e}" if kes else "never held",
        "phi",
        res.phi_J,
    )
