"""scripts/morphology_choices.py: its core function on one tiny grain, the normalisers and the score."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest

from jamjax import morphology as M

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mc():
    spec = importlib.util.spec_from_file_location("morphology_choices", ROOT / "scripts" / "morphology_choices.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def tiny(mc):
    return mc.tiny_grain()


def test_measure_choice_on_a_tiny_grain_matches_measure_grain(mc, tiny):
    choice = mc.Choice(px_per_grain=200.0)
    masks: dict = {}
    rec = mc.measure_choice(tiny, choice, masks)
    ref = M.measure_grain(tiny, px_per_grain=200.0, params=M.MorphologyParams())
    assert rec["sphericity"] == pytest.approx(ref.sphericity)
    assert rec["roundness"] == pytest.approx(ref.roundness)
    assert mc.roughness(rec, "r2d") == pytest.approx(ref.roughness)
    assert 0.5 < rec["sphericity"] <= 1.0 and rec["roughness_px"] > 0
    # the projection is cached and reused by a second choice at the same plane and resolution
    assert len(masks) == 1
    rec3 = mc.measure_choice(tiny, mc.Choice(window=1.0, it=3, px_per_grain=200.0), masks)
    assert len(masks) == 1 and rec3["sphericity"] == rec["sphericity"]
    assert rec3["roughness_px"] != rec["roughness_px"]


def test_normalisers_are_the_stated_lengths(mc, tiny):
    rec = mc.measure_choice(tiny, mc.Choice(px_per_grain=200.0))
    r2d = mc.roughness(rec, "r2d")
    assert mc.roughness(rec, "d2d") == pytest.approx(r2d / 2)
    assert mc.roughness(rec, "rcirc") == pytest.approx(rec["roughness_px"] / rec["rcirc_px"])
    assert mc.roughness(rec, "dsp") == pytest.approx(rec["roughness_px"] / rec["px_per_dsp"])
    assert rec["rins_px"] < 0.5 * rec["d2d_px"] < rec["rcirc_px"]
    assert set(mc.NORMALISERS) == {"r2d", "d2d", "rcirc", "rins", "dsp"}


def test_score_is_zero_on_the_published_values_and_scales_residuals(mc):
    def rec_for(v, bump=0.0):
        # d2d 2 px so that r2d = 1: roughness_px is chi_RH itself
        return {"sphericity": v[0] + bump, "roundness": v[1], "roughness_px": v[2], "d2d_px": 2.0,
                "rcirc_px": 1.0, "rins_px": 1.0, "px_per_dsp": 1.0, "roundness_status": "ok"}  # fmt: skip

    exact = {mc._grain_key(s, d): rec_for(v) for (s, d), v in mc.PUBLISHED.items()}
    s = mc.score(exact, "r2d")
    assert s["score"] == pytest.approx(0.0, abs=1e-12) and s["rms_all"] == pytest.approx(0.0, abs=1e-12)
    off = {mc._grain_key(sf, d): rec_for(v, bump=0.01) for (sf, d), v in mc.PUBLISHED.items()}
    s = mc.score(off, "r2d")
    assert s["rms_sphericity"] == pytest.approx(0.01)
    assert s["rms_roundness"] == pytest.approx(0.0, abs=1e-12)
    assert s["score"] == pytest.approx(math.sqrt(((0.01 / mc.SCALE["sphericity"]) ** 2) / 3))


def test_grid_holds_the_current_preset_and_keys_are_unique(mc):
    grid = mc.factorial_grid()
    assert mc.DEFAULT in grid
    assert len({c.key for c in grid}) == len(grid)
    assert mc.DEFAULT.params() == M.MorphologyParams.preset("paper")
    for c in mc.targeted_grid(mc.DEFAULT):
        assert c.params() is not None  # every targeted choice is a valid MorphologyParams
