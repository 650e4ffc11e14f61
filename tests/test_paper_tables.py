"""scripts/paper_tables.py: the factor tables (levels of one changed setting beside the paper), on synthetic
study records whose answers are known by construction."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from scenes import script_module


@pytest.fixture(scope="module")
def pt():
    with script_module("paper_tables") as mod:
        yield mod


def _level(root: Path, level: str, rows: list[tuple[str, float, float, float, float]]) -> None:
    """A factor level's study folder: rows of (grain type, d_sp, mu, phi_J, sphericity)."""
    d = root / "factors" / "seed" / level
    d.mkdir(parents=True)
    jam = dict(phi_init=0.1, rate=1e-5, ke_per_mass=1e-16, p_target=1e-5, dt_frac=0.02, max_steps=1000)
    cases = [dict(grain_type=g, d_sp=ds, mu=mu, realizations=2) for g, ds, mu, _, _ in rows]
    (d / "study.json").write_text(json.dumps(dict(name="t", settings=dict(n_grains=4, jam=jam, seed=int(level)),
                                                  cases=cases)))  # fmt: skip
    recs = [dict(key=f"{g}/{ds}/{mu}", grain_type=g, d_sp=ds, mu=mu, realizations=2, status="ok", n_jammed=2,
                 phi_j=phi, phi_j_std=0.01, morphology=dict(sphericity=s, roundness=0.6, roughness=0.04),
                 details=dict(subparticles=[4 * 70, 4 * 70]), wall_s=1.0, finished="2026-01-01T00:00:00")
            for g, ds, mu, phi, s in rows]  # fmt: skip
    (d / "cases.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))


def test_factor_table_spread_and_correlation(pt, tmp_path):
    paper = {("regular_rough", 0.2, 0.0): dict(phi_j=0.62, sphericity=0.88, roundness=0.62, roughness=0.055)}
    # phi_J rises with sphericity over the three levels: correlation +1; mean 0.60, std 0.01
    for lv, (phi, s) in {"1": (0.59, 0.80), "2": (0.60, 0.82), "3": (0.61, 0.84)}.items():
        _level(tmp_path, lv, [("regular_rough", 0.2, 0.0, phi, s)] + ([("regular_smooth", 0.2, 0.0, 0.6, 0.9)]
                                                                      if lv == "1" else []))  # fmt: skip
    text = "\n".join(pt.factor_sections(tmp_path, paper))
    assert "### Factor: seed (rough grain, d_sp 0.2)" in text
    assert "smooth grain" not in text  # run at one level only: no table
    assert "| 2 | 0.820 | 0.600 | 0.040 | 70 | 0.600 ± 0.010 (-0.020) |" in text
    assert "over 3 levels phi_J 0.600 ± 0.010 (std), 0.590 to 0.610; the paper 0.620, -0.020 from the mean" in text
    assert "chi_S +1.00" in text
    assert "--seed 3 --out out/study_seed3" in text


def test_no_factors_no_section(pt, tmp_path):
    assert pt.factor_sections(tmp_path, {}) == []
