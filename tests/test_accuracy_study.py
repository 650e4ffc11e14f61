"""scripts/accuracy_vs_time.py: the paired analysis (bias, its standard error, spread, Pareto front,
recommendation) on synthetic records whose answers are known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenes import script_module


@pytest.fixture(scope="module")
def avt():
    with script_module("accuracy_vs_time") as mod:
        yield mod


def _rec(system, protocol, k, reals, phi, steps, converged=None, core_s=1.0):
    return dict(key=f"{system}/{protocol}/{k}", realizations=list(reals), phi_J=list(phi), z=[5.0] * len(reals),
                steps=list(steps), converged=list(converged or [True] * len(reals)), core_s_per_jam=core_s,
                machine={"load_avg_1min": 1.0})  # fmt: skip


SYSTEMS = {"s": ("spheres", 100, 0.2)}


def _records(ref, fast, blocks=2):
    """Two blocks of four realizations each for the reference and the default protocol."""
    out = []
    for k in range(blocks):
        idx = range(4 * k, 4 * k + 4)
        out.append(_rec("s", "reference", k, idx, ref[4 * k : 4 * k + 4], [1000] * 4, core_s=10.0))
        out.append(_rec("s", "default", k, idx, fast[4 * k : 4 * k + 4], [100] * 4, core_s=1.0))
    return out


def test_paired_bias_and_its_standard_error(avt):
    rng = np.random.default_rng(1)
    ref = 0.58 + 0.005 * rng.standard_normal(8)  # spread across insertions ...
    d = -0.003 + 0.0005 * rng.standard_normal(8)  # ... much larger than the scatter of the paired difference
    rows = avt.summarize(_records(ref, ref + d), SYSTEMS)
    row = next(r for r in rows if r["protocol"] == "default")
    assert row["pairs"] == 8 and row["R"] == 8 and row["jammed"] == 8
    assert row["bias"] == pytest.approx(d.mean())
    assert row["bias_se"] == pytest.approx(d.std(ddof=1) / math.sqrt(8))
    assert row["phi_std"] == pytest.approx((ref + d).std(ddof=1))
    assert row["unpaired_se"] > 5 * row["bias_se"]  # pairing is what resolves the small bias
    assert row["steps_mean"] == 100 and row["particle_steps"] == 100 * 100 and row["core_s"] == 1.0
    reference = next(r for r in rows if r["protocol"] == "reference")
    assert "bias" not in reference and reference["phi_mean"] == pytest.approx(ref.mean())


def test_unjammed_realizations_are_left_out_of_the_pairs(avt):
    ref = np.full(8, 0.58)
    fast = np.full(8, 0.575)
    recs = _records(ref, fast)
    recs[1]["converged"][0] = False  # the default's realization 0 did not jam
    recs[1]["phi_J"][0] = 0.3  # its box fraction must not enter the bias
    row = next(r for r in avt.summarize(recs, SYSTEMS) if r["protocol"] == "default")
    assert row["pairs"] == 7 and row["jammed"] == 7 and row["R"] == 8
    assert row["bias"] == pytest.approx(-0.005)
    # a protocol that lost a realization is never recommended
    assert not any("jamjax default" in line for line in avt.recommend(avt.summarize(recs, SYSTEMS)))


def test_recommend_takes_the_cheapest_protocol_within_the_target(avt):
    rng = np.random.default_rng(2)
    ref = 0.58 + 0.004 * rng.standard_normal(8)
    rows = avt.summarize(_records(ref, ref - 0.001 + 1e-5 * rng.standard_normal(8)), SYSTEMS)
    lines = avt.recommend(rows, targets=(0.0005, 0.002))
    assert "paper's cap 1e-6" in lines[0]  # 0.001 off: only the reference is within 0.0005
    assert "jamjax default" in lines[1] and "100 steps" in lines[1]


def test_pareto_front(avt):
    pts = [(1.0, 0.01), (2.0, 0.005), (3.0, 0.02), (4.0, 0.0), (2.5, 0.005)]
    assert avt.pareto(pts) == [0, 1, 3]


def test_blocks_extend_every_protocol_by_the_same_insertions(avt):
    bl = avt.blocks(SYSTEMS, rounds=2, block=4)
    sphere_protocols = [k for k, v in avt.PROTOCOLS.items() if "spheres" in v[2]]
    assert [b["protocol"] for b in bl[: len(sphere_protocols)]] == sphere_protocols  # round 0 first
    assert {tuple(b["realizations"]) for b in bl if b["round"] == 1} == {(4, 5, 6, 7)}
    assert len({b["key"] for b in bl}) == len(bl)


def test_next_blocks_extends_only_what_is_not_resolved(avt):
    rng = np.random.default_rng(3)
    ref = 0.58 + 0.004 * rng.standard_normal(8)
    only = {"s": SYSTEMS["s"]}
    one_round = [r for r in _records(ref, ref + 0.01 * rng.standard_normal(8), blocks=1)]
    protocols = ["reference", "default"]
    # the first round of every protocol comes first, whatever the target
    assert [b["key"] for b in avt.next_blocks([], only, 1, 4, 0.001, 3, protocols)] == ["s/reference/0", "s/default/0"]
    # a scattered paired difference (s.e. ~0.005): one more block of it, and of the reference first
    nxt = avt.next_blocks(one_round, only, 1, 4, 0.001, 3, protocols)
    assert [b["key"] for b in nxt] == ["s/reference/1", "s/default/1"]
    assert nxt[1]["realizations"] == [4, 5, 6, 7]
    assert avt.next_blocks(one_round, only, 1, 4, 0.001, 1, protocols) == []  # --max-rounds reached
    assert avt.next_blocks(one_round, only, 1, 4, None, 3, protocols) == []  # no target: the rounds only
    tight = _records(ref, ref - 0.002 + 1e-5 * rng.standard_normal(8), blocks=1)
    assert avt.next_blocks(tight, only, 1, 4, 0.001, 3, protocols) == []  # resolved


def test_next_blocks_extend_the_protocols_with_fewest_blocks_first(avt):
    """A protocol ahead of the others waits: each next block goes to the lowest round."""
    rng = np.random.default_rng(5)
    phi = lambda: list(0.58 + 0.01 * rng.standard_normal(4))  # noqa: E731  (scattered: s.e. > 0.001)
    recs = [
        _rec("s", "reference", 0, range(4), phi(), [1000] * 4),
        _rec("s", "default", 0, range(4), phi(), [100] * 4),
        _rec("s", "default", 1, range(4, 8), phi(), [100] * 4),  # a block ahead
        _rec("s", "dt_0.05", 0, range(4), phi(), [50] * 4),
    ]
    nxt = avt.next_blocks(recs, {"s": SYSTEMS["s"]}, 1, 4, 0.001, 5, ["reference", "default", "dt_0.05"])
    assert [b["key"] for b in nxt] == ["s/reference/1", "s/dt_0.05/1", "s/reference/2", "s/default/2"]


def test_report_block_replaces_only_the_generated_part(avt, tmp_path):
    rng = np.random.default_rng(4)
    ref = 0.58 + 0.004 * rng.standard_normal(8)
    recs = _records(ref, ref - 0.002 + 0.002 * rng.standard_normal(8))
    for r in recs:
        r["machine"] = {"date": "2026-01-02T00:00", "cpu_model": "cpu", "cores": 2, "load_avg_1min": 1.0}
    rows = avt.summarize(recs, SYSTEMS)
    path = tmp_path / "r.md"
    path.write_text(f"# title\n\nhand-written before\n\n{avt.BEGIN}\nold\n{avt.END}\n\nhand-written after\n")
    avt.write_report(path, avt.report_block(rows, recs, "cmd", "fig.png", 0.001))
    text = path.read_text()
    assert text.startswith("# title\n\nhand-written before\n\n") and text.endswith("\n\nhand-written after\n")
    assert "old" not in text and "| s | jamjax default" in text and "2026-01-02" in text
    need = avt.needed_realizations(rows, 0.001)["s"]
    sd = next(r for r in rows if r["protocol"] == "default")["diff_std"]
    assert need == math.ceil((sd / 0.001) ** 2) and f"about {need}" in text
    path.write_text("no markers\n")
    with pytest.raises(SystemExit, match="no generated block"):
        avt.write_report(path, "x")


def test_pairs_form_only_within_one_grain_library(avt):
    # blocks 0 on one library, blocks 1 on another: the default is +0.002 on the first, -0.004 on the second
    grains = {"grains_mu0.2": avt.SYSTEMS["grains_mu0.2"]}
    ref = np.linspace(0.52, 0.53, 8)
    fast = ref + np.r_[np.full(4, 0.002), np.full(4, -0.004)] + 2e-4 * np.tile(np.arange(4), 2)
    recs = [dict(r, key="grains_mu0.2/" + r["key"].split("/", 1)[1], library=["aaa", "bbb"][int(r["key"][-1])])
            for r in _records(ref, fast)]  # fmt: skip
    row = next(r for r in avt.summarize(recs, grains) if r["protocol"] == "default")
    assert row["pairs"] == 8 and row["bias"] == pytest.approx(-0.001 + 3e-4)
    recs[2]["library"] = "ccc"  # the reference's block 1 on a third library: its realizations no longer pair
    row = next(r for r in avt.summarize(recs, grains) if r["protocol"] == "default")
    assert row["pairs"] == 4 and row["bias"] == pytest.approx(0.002 + 3e-4)
    recs[2]["library"] = "bbb"
    split = "\n".join(avt.library_split(recs))
    assert "library aaa | library bbb" in split
    assert "+0.0023 ± 0.0001 (4)" in split and "-0.0037 ± 0.0001 (4)" in split
    assert f"| paper's cap 1e-6: phi_J mean ± std (R) | {ref[:4].mean():.4f} ± {ref[:4].std(ddof=1):.4f} (4) |" in split
    assert avt.library_split([r for r in recs if r["library"] == "aaa"]) == []  # one library: nothing to split
