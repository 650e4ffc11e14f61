"""scripts/bench_vs_lammps.py: the step timing's summary over rounds, on synthetic rows whose answers are
known by construction (the timings themselves are benchmarks, never asserted)."""

from __future__ import annotations

import pytest
from scenes import script_module


@pytest.fixture(scope="module")
def bvl():
    with script_module("bench_vs_lammps") as mod:
        yield mod


def _row(code, rnd, us, state="dense"):
    extra = {"version": "x"} if code == "lammps" else {"kernel": "native", "rebuilds": 1}
    return dict(code=code, state=state, dtype="float64", B=1, round=rnd, us_per_particle_step=us, **extra)


def test_ratio_pairs_each_round_with_lammps_of_the_same_round(bvl):
    # the load grows from round to round for both codes alike: paired by round, every ratio is 0.9
    rows = [_row("lammps", 0, 0.10), _row("jamjax", 0, 0.09), _row("lammps", 1, 0.20), _row("jamjax", 1, 0.18),
            _row("lammps", 2, 0.30), _row("jamjax", 2, 0.27)]  # fmt: skip
    out = {r["code"]: r for r in bvl.summarize(rows)}
    jj = out["jamjax"]
    assert jj["rounds"] == 3
    assert jj["ratio_to_lammps"] == pytest.approx(0.9)
    assert jj["ratio_min"] == pytest.approx(0.9) and jj["ratio_max"] == pytest.approx(0.9)
    assert jj["us_per_particle_step"] == pytest.approx(0.18)  # the median round
    assert out["lammps"]["ratio_to_lammps"] == pytest.approx(1.0)


def test_ratio_is_the_median_of_rounds_and_the_range_is_kept(bvl):
    jamjax = [_row("jamjax", k, us) for k, us in enumerate((0.08, 0.2, 0.095))]
    rows = [_row("lammps", k, 0.1) for k in range(3)] + jamjax
    jj = next(r for r in bvl.summarize(rows) if r["code"] == "jamjax")
    assert jj["ratio_to_lammps"] == pytest.approx(0.95)  # one loaded round (2.0) does not move the median
    assert (jj["ratio_min"], jj["ratio_max"]) == (pytest.approx(0.8), pytest.approx(2.0))


def test_without_lammps_there_is_no_ratio(bvl):
    (jj,) = bvl.summarize([_row("jamjax", 0, 0.1)])
    assert jj["ratio_to_lammps"] is None and jj["ratio_min"] is None


def test_states_are_paired_separately(bvl):
    rows = [_row("lammps", 0, 0.1), _row("jamjax", 0, 0.1), _row("lammps", 0, 0.02, "dilute"),
            _row("jamjax", 0, 0.01, "dilute")]  # fmt: skip
    got = {(r["state"], r["code"]): r["ratio_to_lammps"] for r in bvl.summarize(rows)}
    assert got[("dense", "jamjax")] == pytest.approx(1.0) and got[("dilute", "jamjax")] == pytest.approx(0.5)
