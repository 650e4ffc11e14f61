"""Tests of jamjax.morphology against analytic shapes (../shared/notes/morphology.md table).

Every expected value below is the continuum value from the note's table (or a closed form written
next to it); tolerances allow for rasterisation at >= 150 px radius, where errors scale like 1/R.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from skimage.draw import polygon2mask

from jamjax import morphology as M

WADELL = M.MorphologyParams.preset("wadell")


# ---------------------------------------------------------------- analytic shapes -----------------
def rotate(p: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return p @ np.array([[c, s], [-s, c]])


def poly_mask(pts: np.ndarray, pad: int = 6, shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Rasterise a polygon (pixel centres inside)."""
    pts = np.asarray(pts, float) + np.asarray(shift)
    lo = np.floor(pts.min(0)) - pad
    hi = np.ceil(pts.max(0)) + pad
    shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
    return polygon2mask(shape, (pts - lo)[:, ::-1])


def circle(R: float, n: int = 4000) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[R * np.cos(t), R * np.sin(t)]


def ellipse(a: float, b: float, rot: float = 0.0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    return rotate(np.c_[a * np.cos(t), b * np.sin(t)], rot)


def ngon(n: int, R: float, rot: float = 0.0) -> np.ndarray:
    t = np.arange(n) * 2 * np.pi / n + rot
    return np.c_[R * np.cos(t), R * np.sin(t)]


def rounded_rect(L: float, W: float, rc: float, rot: float = 0.0, n: int = 400) -> np.ndarray:
    pts = []
    for cx, cy, a0 in [
        (L / 2 - rc, W / 2 - rc, 0.0),
        (-L / 2 + rc, W / 2 - rc, np.pi / 2),
        (-L / 2 + rc, -W / 2 + rc, np.pi),
        (L / 2 - rc, -W / 2 + rc, 1.5 * np.pi),
    ]:
        t = a0 + np.linspace(0, np.pi / 2, n)
        pts.append(np.c_[cx + rc * np.cos(t), cy + rc * np.sin(t)])
    return rotate(np.vstack(pts), rot)


def rough_circle(R: float, eps: float, m: int) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 8000, endpoint=False)
    r = R * (1 + eps * np.sin(m * t))
    return np.c_[r * np.cos(t), r * np.sin(t)]


@pytest.fixture(scope="module")
def disc():
    return M.measure_mask(poly_mask(circle(150)))


# ---------------------------------------------------------------- circle -------------------------
def test_circle_descriptors(disc):
    assert disc.sphericity == pytest.approx(1.0, abs=0.01)
    assert disc.sphericity <= 1.0  # area and enclosing circle from the same contour
    assert disc.roundness == pytest.approx(1.0, abs=0.02)
    assert disc.roundness_status == "ok"
    assert 0.0 <= disc.roughness < 0.003  # pixel staircase only (~0.25 px RMS / 150 px)
    assert disc.d2d_px == pytest.approx(300.0, rel=0.01)
    assert disc.inscribed.r == pytest.approx(150.0, abs=1.0)
    assert disc.circumscribed.r == pytest.approx(150.0, abs=1.0)
    # centroid: the polygon was centred on pixel coordinates (156, 156) by poly_mask (pad 6 + floor)
    assert disc.centroid[0] == pytest.approx(156.0, abs=0.2)
    assert disc.centroid[1] == pytest.approx(156.0, abs=0.2)


# ---------------------------------------------------------------- sphericity ---------------------
@pytest.mark.parametrize(
    "pts, expected",
    [
        (ellipse(300, 150), 0.5),
        (ngon(3, 200), (3 / (2 * np.pi)) * np.sin(2 * np.pi / 3)),  # 0.41350
        (ngon(4, 150 * np.sqrt(2)), 2 / np.pi),  # 0.63662
        (ngon(6, 170), (6 / (2 * np.pi)) * np.sin(2 * np.pi / 6)),  # 0.82699
        (rounded_rect(400, 200, 1e-3), 4 * 400 * 200 / (np.pi * (400**2 + 200**2))),  # 0.50930
        (rounded_rect(300, 100, 50), 0.39405),  # stadium
        (rounded_rect(300, 150, 30), 0.56279),
    ],
)
def test_sphericity_analytic(pts, expected):
    m = M.measure_mask(poly_mask(pts))
    assert m.sphericity == pytest.approx(expected, rel=0.015)


def test_obtuse_triangle_uses_minimum_not_circumcircle():
    # (0,0),(10,0),(5,1) scaled x40: the minimum enclosing circle has the long side as diameter
    m = M.measure_mask(poly_mask(np.array([[0, 0], [10, 0], [5, 1]]) * 40.0))
    assert m.circumscribed.r == pytest.approx(200.0, abs=1.0)
    assert m.sphericity == pytest.approx(0.06366, rel=0.05)
    assert m.sphericity > 0.03  # the circumcircle would give 0.00942


# ---------------------------------------------------------------- bad input ----------------------
def test_bad_inputs():
    with pytest.raises(ValueError, match="no foreground|no grain"):
        M.measure_mask(np.zeros((50, 50), bool))
    with pytest.raises(ValueError, match="every pixel"):
        M.measure_mask(np.ones((50, 50), bool))
    with pytest.raises(ValueError, match="uniform"):
        M.measure_image(np.full((50, 50), 7, np.uint8))
    with pytest.raises(ValueError, match="empty"):
        M.measure_mask(np.zeros((0, 0), bool))
    two = np.zeros((200, 400), bool)
    two[50:150, 20:120] = True
    two[50:150, 250:380] = True
    with pytest.raises(ValueError, match="disconnected"):
        M.measure_mask(two)
    m = M.measure_mask(two, select="largest")  # an explicit choice works
    assert m.area_px == pytest.approx(100 * 130, rel=0.02)
    edge = np.zeros((100, 100), bool)
    edge[:60, 20:80] = True
    with pytest.raises(ValueError, match="border"):
        M.measure_mask(edge)
    tiny = np.zeros((40, 40), bool)
    tiny[10:20, 10:20] = True
    with pytest.raises(ValueError, match="too small"):
        M.measure_mask(tiny)
    with pytest.raises(ValueError):
        M.MorphologyParams(lowess_window_d2d=0.0)
    with pytest.raises(ValueError):
        M.MorphologyParams(roughness_norm="diameter")


# ---------------------------------------------------------------- roundness ----------------------
@pytest.fixture(scope="module")
def rounded_squares():
    out = {}
    for rc in (20, 40, 60):
        mask = poly_mask(rounded_rect(200, 200, rc, rot=0.1))
        out[rc] = (M.measure_mask(mask, params=WADELL), M.measure_mask(mask))
    return out


@pytest.mark.parametrize("rc", [20, 40, 60])
def test_rounded_square_roundness_is_2rc_over_s(rounded_squares, rc):
    w, p = rounded_squares[rc]
    assert w.roundness == pytest.approx(2 * rc / 200, abs=0.05)
    assert w.roundness_status == "ok" and len(w.corners) == 4
    # the paper's surface (LOWESS over D_2D/2) blunts corners: never sharper than the geometry
    assert p.roundness >= w.roundness - 0.02
    # sphericity from the note's closed form (s^2-(4-pi) rc^2)/(pi((s/2-rc) sqrt2 + rc)^2)
    s = 200.0
    exp = (s**2 - (4 - np.pi) * rc**2) / (np.pi * ((s / 2 - rc) * np.sqrt(2) + rc) ** 2)
    assert w.sphericity == pytest.approx(exp, rel=0.015)


def test_roundness_monotone_in_corner_radius(rounded_squares):
    for k in (0, 1):  # both presets
        r = [rounded_squares[rc][k].roundness for rc in (20, 40, 60)]
        assert r[0] < r[1] < r[2]


def test_stadium_and_rounded_rectangle_roundness():
    st = poly_mask(rounded_rect(300, 100, 50, rot=0.2))
    # corner radius = inscribed radius: 1 geometrically; the paper's blunting surface fits 4 arcs
    assert M.measure_mask(st, params=WADELL).roundness > 0.95
    assert M.measure_mask(st).roundness > 0.9
    rr = M.measure_mask(poly_mask(rounded_rect(300, 150, 30, rot=0.2)), params=WADELL)
    assert rr.roundness == pytest.approx(0.4, abs=0.05)  # 2 r_c / W


def test_ellipse_roundness_in_the_algorithms_range():
    m = M.measure_mask(poly_mask(ellipse(300, 150, rot=0.3)), params=WADELL)
    assert 0.5 < m.roundness < 0.8  # note: ideal b/a = 0.5, this algorithm ~0.6 for 2:1
    assert m.roundness_status == "ok"


def test_sharp_triangle_gives_defined_zero_roundness():
    m = M.measure_mask(poly_mask(ngon(3, 200, rot=0.1)), params=WADELL)
    assert m.roundness < 0.1  # sharp corners -> 0
    d = m.to_dict()
    assert all(np.isfinite(d[k]) for k in ("sphericity", "roundness", "roughness", "roundness_raw"))
    if m.roundness_status == "no_corner_circle":
        assert m.roundness == 0.0 and m.corners == []


# ---------------------------------------------------------------- roughness ----------------------
def test_sinusoidal_roughness_is_eps_over_sqrt2():
    eps, R = 0.02, 160.0
    m = M.measure_mask(poly_mask(rough_circle(R, eps, 24)))
    assert m.roughness == pytest.approx(eps / np.sqrt(2), rel=0.1)
    assert m.roughness_px == pytest.approx(m.roughness * m.d2d_px / 2)
    assert m.roughness_px == pytest.approx(eps * R / np.sqrt(2), rel=0.1)  # what roughness_norm="px" reports
    # smooth disc: pixel staircase only, an order of magnitude below
    assert M.measure_mask(poly_mask(circle(R))).roughness < 0.2 * m.roughness


# ---------------------------------------------------------------- invariances --------------------
def test_rotation_invariance():
    res = [M.measure_mask(poly_mask(rounded_rect(300, 150, 30, rot=a)), params=WADELL) for a in (0.0, 0.45, 1.1)]
    for key, tol in (("sphericity", 0.01), ("roundness", 0.04), ("roughness", 0.003)):
        v = [getattr(m, key) for m in res]
        assert max(v) - min(v) < tol, (key, v)


def test_contour_start_point_invariance():
    c = M.outer_contour(M.grain_mask(poly_mask(rounded_rect(300, 150, 30, rot=0.3))))
    res = [M.measure_contour(np.roll(c, k, axis=0), params=WADELL) for k in (0, 211, 517)]
    res.append(M.measure_contour(c[::-1], params=WADELL))  # orientation too
    for key, tol in (("sphericity", 1e-9), ("d2d_px", 1e-9), ("roundness", 0.02), ("roughness", 0.002)):
        v = [getattr(m, key) for m in res]
        assert max(v) - min(v) <= tol, (key, v)


def test_resolution_convergence():
    for params in (M.MorphologyParams(), WADELL):
        lo = M.measure_mask(poly_mask(ellipse(160, 120, rot=0.2)), params=params)
        hi = M.measure_mask(poly_mask(ellipse(320, 240, rot=0.2)), params=params)
        for key in ("sphericity", "roundness", "roughness"):
            assert abs(getattr(hi, key) - getattr(lo, key)) < 0.01, key


def test_image_and_mask_paths_agree(tmp_path):
    import cv2

    mask = poly_mask(ellipse(160, 100, rot=0.4))
    img = np.where(mask, 40, 215).astype(np.uint8)  # dark grain on a bright field (bright-field microscope)
    img[img == 215] += np.random.default_rng(0).integers(0, 30, (img == 215).sum()).astype(np.uint8)
    path = tmp_path / "grain.png"
    cv2.imwrite(str(path), img)
    a = M.measure_image(path, pixel_size_um=2.5)
    b = M.measure_mask(mask)
    assert a.sphericity == pytest.approx(b.sphericity, abs=1e-9)
    assert a.d2d_um == pytest.approx(2.5 * b.d2d_px)
    holed = mask.copy()
    holed[140:150, 150:170] = False  # a hole (e.g. a bright reflection) is filled
    assert M.measure_mask(holed).area_px == pytest.approx(b.area_px, rel=1e-9)


# ---------------------------------------------------------------- BPM grains ---------------------
def rsa_sphere(d_sp: float, seed: int = 0, n_try: int = 12000) -> np.ndarray:
    """Sphere centres (unit subparticle diameter) of a grain of diameter 1/d_sp: random sequential
    addition, shell first (like the paper's wall-smoothed grains), then the interior."""
    R = 0.5 / d_sp - 0.5
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n_try // 3, 3))
    shell = R * v / np.linalg.norm(v, axis=1)[:, None]
    c = rng.uniform(-R, R, (n_try, 3))
    acc = np.empty((0, 3))
    for p in np.vstack([shell, c[np.linalg.norm(c, axis=1) <= R]]):
        if len(acc) == 0 or np.min(np.sum((acc - p) ** 2, axis=1)) >= 1.0:
            acc = np.vstack([acc, p])
    return acc


def test_bpm_sphere_grain():
    fine = M.measure_grain(rsa_sphere(0.1), px_per_grain=400)
    coarse = M.measure_grain(rsa_sphere(0.2), px_per_grain=400)
    assert fine.sphericity > 0.93
    assert fine.roundness > 0.9
    assert coarse.roughness > fine.roughness > 0.003  # chi_RH grows with d_sp (Tables 3-4)
    assert fine.px_per_dsp == pytest.approx(400 * 0.1, rel=0.15)  # D_2D ~ 1/d_sp subparticle diameters


def test_projection_plane_has_the_largest_area():
    g = np.stack(np.meshgrid(np.arange(12.0), np.arange(7.0), np.arange(3.0), indexing="ij"), -1).reshape(-1, 3)
    g = g @ np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0].T  # arbitrary body orientation
    ax = M.principal_axes(g)
    area = {}
    for k, (i, j) in enumerate([(0, 1), (0, 2), (1, 2)]):
        area[k] = M.rasterize_discs(g @ np.vstack([ax[i], ax[j]]).T, px_per_unit=8).sum()
    assert area[0] > area[1] > area[2]
    p = M.project_grain(g, px_per_dsp=8)
    assert p.mask.sum() == pytest.approx(area[0], rel=0.01)
    one = M.rasterize_discs(np.zeros((1, 2)), radius=0.5, px_per_unit=200)
    assert one.sum() == pytest.approx(np.pi * 100**2, rel=0.002)


class _FakeGrain:
    def __init__(self, offsets, d_sp_abs, name=None):
        self.offsets, self.d_sp_abs = offsets, d_sp_abs
        if name:
            self.name = name


class _FakeLibrary:
    def __init__(self, grains):
        self.grains = grains

    @classmethod
    def load(cls, path):
        return _LIB


_SPHERE = rsa_sphere(0.2, seed=2)
_LIB = _FakeLibrary([_FakeGrain(_SPHERE * 2e-4, 2e-4, "a"), _FakeGrain(_SPHERE[:, [1, 2, 0]] * 1e-3, 1e-3)])


def test_library_adapter_and_batch():
    gs = M.library_grains(_LIB)
    assert [g.name for g in gs] == ["a", "grain_1"]
    assert gs[0].d_sp_abs == 2e-4
    lib = M.measure_library(_LIB, px_per_dsp=40)
    ref = M.measure_grain(_SPHERE, px_per_dsp=40)  # same grain in subparticle units
    assert lib.grains[0].sphericity == pytest.approx(ref.sphericity, abs=1e-6)
    assert lib.grains[0].px_per_dsp == 40
    d = lib.to_dict()
    assert d["n_grains"] == 2 and set(d["mean"]) >= {"sphericity", "roundness", "roughness", "d2d_px"}
    v = [g["sphericity"] for g in d["grains"]]
    assert d["mean"]["sphericity"] == pytest.approx(np.mean(v))
    assert d["std"]["sphericity"] == pytest.approx(np.std(v))
    with pytest.raises(ValueError, match="no grains"):
        M.library_grains(_FakeLibrary([]))
    with pytest.raises(ValueError, match="d_sp_abs"):
        M.library_grains([object()])
    with pytest.raises(ValueError, match="positive"):
        M.library_grains([_FakeGrain(_SPHERE, 0.0)])


# ---------------------------------------------------------------- CLI ----------------------------
def test_cli_image_and_library(tmp_path, monkeypatch):
    import json
    import sys
    import types

    import cv2
    from typer.testing import CliRunner

    from jamjax.cli import app

    path = tmp_path / "g.png"
    cv2.imwrite(str(path), np.where(poly_mask(circle(150)), 30, 220).astype(np.uint8))
    runner = CliRunner()
    r = runner.invoke(app, ["morph", str(path), "--pixel-um", "2", "--json", "--figure", str(tmp_path / "f.png")])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["sphericity"] == pytest.approx(1, abs=0.01) and d["roundness"] == pytest.approx(1, abs=0.02)
    assert d["roughness"] < 0.003 and d["d2d_um"] == pytest.approx(2 * d["d2d_px"])
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert runner.invoke(app, ["morph"]).exit_code != 0  # neither image nor library
    assert runner.invoke(app, ["morph", str(tmp_path / "missing.png")]).exit_code != 0
    assert runner.invoke(app, ["morph", str(path), "--preset", "nope"]).exit_code != 0

    fake = types.ModuleType("jamjax.grains")
    fake.GrainLibrary = _FakeLibrary
    monkeypatch.setitem(sys.modules, "jamjax.grains", fake)
    lib = tmp_path / "lib.npz"
    lib.write_bytes(b"")
    r = runner.invoke(app, ["morph", "--library", str(lib), "--px-per-dsp", "40", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["n_grains"] == 2 and len(d["grains"]) == 2 and d["px_per_dsp"]["mean"] == 40
    assert {"sphericity", "roundness", "roughness", "d2d_px"} <= set(d["grains"][0])


def test_cli_exit_codes(tmp_path, monkeypatch):
    """2: a bad command line (typer's usage error); 1: an input that cannot be measured; no traceback."""
    import sys
    import types

    import cv2
    from typer.testing import CliRunner

    from jamjax.cli import app
    from jamjax.cli.morph import Foreground, Orientation, Preset

    assert {p.value for p in Preset} == set(M.PRESETS)
    assert {f.value for f in Foreground} == {"auto", "dark", "bright"}
    assert {o.value for o in Orientation} == {"pca", "max_area"}
    good = tmp_path / "g.png"
    cv2.imwrite(str(good), np.where(poly_mask(circle(60)), 30, 220).astype(np.uint8))
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    two = np.full((200, 400), 220, np.uint8)
    two[50:150, 20:120] = two[50:150, 250:380] = 30
    twop = tmp_path / "two.png"
    cv2.imwrite(str(twop), two)
    lib = tmp_path / "lib.npz"
    lib.write_bytes(b"")
    fake = types.ModuleType("jamjax.grains")
    fake.GrainLibrary = _FakeLibrary
    monkeypatch.setitem(sys.modules, "jamjax.grains", fake)
    runner = CliRunner()

    def run(*args: str):
        r = runner.invoke(app, ["morph", *args])
        assert "Traceback" not in r.output and not isinstance(r.exception, (ValueError, OSError)), r.output
        return r

    h = run("--help")
    assert h.exit_code == 0
    for text in ("--pixel-um", "paper|wadell", "auto|dark|bright", "pca|max_area", "default: paper", "900.0"):
        assert text in h.output, text
    for args in (
        [],  # neither IMAGE nor --library
        [str(good), "--library", str(lib)],  # both
        [str(tmp_path / "missing.png")],
        [str(good), "--preset", "nope"],
        [str(good), "--foreground", "grey"],
        ["--library", str(lib), "--orientation", "sideways"],
        [str(good), "--pixel-size", "2"],  # the old flag name
        [str(good), "--pixel-um", "0"],
        [str(good), "--select", "-1"],
        ["--library", str(lib), "--pixel-um", "2"],
        ["--library", str(lib), "--px-per-dsp", "-3"],
        ["--library", str(lib), "--grain", "5"],  # the library has 2 grains
    ):
        assert run(*args).exit_code == 2, args
    for args, why in (
        ([str(bad)], "could not read"),
        ([str(twop)], "disconnected grains"),
    ):
        r = run(*args)
        assert r.exit_code == 1 and why in r.output, (args, r.output)
    assert run(str(twop), "--select", "largest", "--pixel-um", "1.5").exit_code == 0
