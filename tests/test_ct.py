"""CT stack input and segmentation (jamjax.physical.ct) on small synthetic stacks with known grains."""

import math

import numpy as np
import pytest
import tifffile

from jamjax.physical import ct, synthetic


def _match(stack, seg):
    """For each segmented envelope: (true label with most overlap, IoU with that true grain)."""
    out = []
    sizes = np.bincount(stack.labels.ravel())
    for e in seg.envelopes:
        sl = tuple(slice(o, o + n) for o, n in zip(e.origin, e.mask.shape))
        tl = stack.labels[sl][e.mask]
        lab = int(np.bincount(tl).argmax())
        inter = int(np.count_nonzero(tl == lab))
        out.append((lab, inter / (e.n_voxels + sizes[lab] - inter) if lab else 0.0))
    return out


@pytest.fixture(scope="module")
def stack():
    # 48^3 voxels at 13 um, grains 120-270 um (9-21 voxels): ~8 whole grains, the rest cut by z faces
    return synthetic.synthetic_stack((48, 48, 48), seed=0, n_candidates=64)


@pytest.fixture(scope="module")
def seg(stack):
    # min separation 78 um = 6 voxels = 0.64 d_min (the paper: 117 um = 0.77 d_min)
    return ct.segment_stack(stack.image, stack.voxel_size_um, min_separation_um=78.0)


def test_segmentation_recovers_grains(stack, seg):
    n_true = int((~stack.cut).sum())
    assert n_true >= 6
    m = _match(stack, seg)
    labels = [lab for lab, _ in m]
    # every kept envelope is one distinct, whole ground-truth grain (no duplicates, no cut grains)
    assert len(set(labels)) == len(labels)
    assert all(not stack.cut[lab - 1] for lab in labels)
    # at most one whole grain lost (merged into a neighbour by the peak rule), none invented
    assert n_true - 1 <= len(seg.envelopes) <= n_true
    assert min(iou for _, iou in m) > 0.7
    # sizes: sphere-equivalent diameter within 8 % of the truth (Otsu sits below the midpoint grey
    # level when the material is the minority class, so the envelopes are slightly dilated)
    d_true = stack.diameters_um[np.array(labels) - 1]
    rel = seg.diameters_um / d_true - 1
    assert np.all(np.abs(rel) < 0.08)
    # grains cut by the stack faces are dropped and counted
    assert seg.n_border >= 1
    assert seg.n_markers >= len(seg.envelopes) + seg.n_border


def test_segment_summary_and_labels(stack, seg):
    s = seg.summary()
    assert s["n_grains"] == len(seg.envelopes) == len(s["equivalent_diameter_um"])
    assert s["params"]["min_separation_vox"] == 6
    assert seg.labels.shape == stack.image.shape
    # each envelope's voxels carry its label in the label volume
    e = seg.envelopes[0]
    sl = tuple(slice(o, o + n) for o, n in zip(e.origin, e.mask.shape))
    assert np.mean(seg.labels[sl][e.mask] == e.label) > 0.98  # fill_holes may add a few voxels


def test_paper_separation_merges_more(stack, seg):
    """The paper's 117 um (9 voxels) is larger than 0.77 d_min here: fewer peaks, never more grains."""
    seg9 = ct.segment_stack(stack.image, stack.voxel_size_um)
    assert seg9.params["min_separation_vox"] == 9
    assert seg9.n_markers <= seg.n_markers


def test_single_sphere_exact_diameter():
    """An isolated digitised sphere of diameter 21 voxels: one envelope, equivalent diameter ~21 voxels."""
    n = 40
    z, y, x = np.mgrid[:n, :n, :n] - (n - 1) / 2
    ball = (z**2 + y**2 + x**2) <= 10.5**2
    img = np.where(ball, 200, 40).astype(np.uint8)
    seg = ct.segment_stack(img, 10.0, presmooth_sigma_vox=0)
    assert len(seg.envelopes) == 1 and seg.n_border == 0
    assert seg.envelopes[0].n_voxels == int(ball.sum())
    assert seg.diameters_um[0] == pytest.approx(210.0, rel=0.01)


def test_tiff_round_trip_file_and_folder(tmp_path, stack):
    p = ct.write_stack(tmp_path / "s.tif", stack.image, 13.0)
    r = ct.read_stack(p)  # voxel size from the ImageJ resolution tags
    assert r.voxel_size_um == pytest.approx(13.0)
    assert np.array_equal(r.data, stack.image)
    d = tmp_path / "slices"
    d.mkdir()
    for i, sl in enumerate(stack.image):  # natural order: 2 before 10
        tifffile.imwrite(d / f"slice_{i}.tif", sl)
    r2 = ct.read_stack(d, voxel_size_um=13.0)
    assert np.array_equal(r2.data, stack.image)
    with pytest.raises(ValueError, match="voxel size"):
        ct.read_stack(d)


def test_read_stack_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        ct.read_stack(tmp_path / "missing.tif", 13.0)
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"not a tiff")
    with pytest.raises(ValueError, match="cannot read"):
        ct.read_stack(bad, 13.0)
    tifffile.imwrite(tmp_path / "flat.tif", np.zeros((4, 8, 9), np.uint8), photometric="minisblack")
    with pytest.raises(ValueError, match="constant"):
        ct.read_stack(tmp_path / "flat.tif", 13.0)
    tifffile.imwrite(tmp_path / "2d.tif", np.arange(30, dtype=np.uint8).reshape(5, 6))
    with pytest.raises(ValueError, match="3D"):
        ct.read_stack(tmp_path / "2d.tif", 13.0)
    with pytest.raises(ValueError, match="voxel size"):
        ct.segment_stack(np.arange(27.0).reshape(3, 3, 3), -1.0)
    with pytest.raises(ValueError, match="min_separation"):
        ct.segment_stack(np.arange(27.0).reshape(3, 3, 3), 1.0, min_separation_um=0)


def test_blockwise_distance_transform_is_exact():
    from scipy import ndimage as ndi

    rng = np.random.default_rng(1)
    m = ndi.binary_opening(rng.random((60, 50, 70)) > 0.25, iterations=2)
    m[10:50, 5:45, 10:60] = True  # a big block whose interior distance exceeds the halo
    d = ct.distance_transform(m, block=16, halo=4)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, ndi.distance_transform_edt(m), rtol=0, atol=1e-5)


def test_envelope_save_load(tmp_path, seg):
    p = ct.save_envelopes(tmp_path / "env.npz", seg.envelopes)
    back = ct.load_envelopes(p)
    assert len(back) == len(seg.envelopes)
    for a, b in zip(seg.envelopes, back):
        assert np.array_equal(a.mask, b.mask) and a.origin == b.origin and a.label == b.label
        assert b.voxel_size_um == a.voxel_size_um
    assert back[0].equivalent_diameter_um == pytest.approx(
        (6 * back[0].n_voxels / math.pi) ** (1 / 3) * back[0].voxel_size_um
    )


def test_bpm_library_from_envelopes(tmp_path, seg):
    """Selected CT envelopes carve into rigid grains (one per envelope) through jamjax.grains."""
    from jamjax.grains import GrainLibrary, lattice_packing
    from jamjax.physical.ct import bpm_library

    envs = seg.envelopes[:3]
    pk = lattice_packing(cells=8, kind="fcc", jitter=0.05, seed=0)
    lib = bpm_library(envs, 0.25, tmp_path / "lib.npz", packing=pk)
    assert len(lib) == 3
    back = GrainLibrary.load(tmp_path / "lib.npz")
    for g in back:
        # equivalent diameter 1/d_sp = 4 subparticle diameters: about 0.74 * 4^3 subparticles (fcc)
        assert 15 < g.n < 80
        assert g.phi_G == pytest.approx(pk.phi, rel=1e-9) and g.n_exposed <= g.n
    with pytest.raises(ValueError):
        bpm_library([], 0.25)


def test_slice_overlay_tints_kept_grains_and_outlines_every_label():
    grey = np.linspace(0, 255, 20 * 30).reshape(20, 30)
    labels = np.zeros((20, 30), int)
    labels[2:10, 2:10] = 1  # kept
    labels[12:18, 15:25] = 2  # dropped (e.g. cut by the border)
    rgb = ct.slice_overlay(grey, labels, kept_labels=[1])
    assert rgb.shape == (20, 30, 3) and rgb.min() >= 0 and rgb.max() <= 1
    kept, dropped, pore = rgb[5, 5], rgb[15, 20], rgb[0, 15]
    assert np.ptp(kept) > 0.05  # tinted: not grey
    assert np.ptp(dropped) < 1e-9 and np.ptp(pore) < 1e-9  # grey
    np.testing.assert_allclose(rgb[2, 5], ct.BOUNDARY_RGB)
    np.testing.assert_allclose(rgb[12, 20], ct.BOUNDARY_RGB)
    with pytest.raises(ValueError, match="shape"):
        ct.slice_overlay(grey, labels[:5])


def test_segmentation_figure_slice_choice_and_errors(tmp_path, stack, seg, monkeypatch):
    drawn = []
    real = ct.slice_overlay
    monkeypatch.setattr(ct, "slice_overlay", lambda g, lab, kept: drawn.append((g, lab)) or real(g, lab, kept))
    p = ct.segmentation_figure(tmp_path / "z7.png", stack.image, seg, z=7)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(drawn[0][0], stack.image[7])
    np.testing.assert_array_equal(drawn[0][1], seg.labels[7])
    with pytest.raises(ValueError, match="outside the stack"):
        ct.segmentation_figure(tmp_path / "bad.png", stack.image, seg, z=48)
    with pytest.raises(ValueError, match=".png"):
        ct.segmentation_figure(tmp_path / "bad.jpg", stack.image, seg)
    no_labels = ct.segment_stack(stack.image, stack.voxel_size_um, min_separation_um=78.0, keep_labels=False)
    with pytest.raises(ValueError, match="keep_labels"):
        ct.segmentation_figure(tmp_path / "bad.png", stack.image, no_labels)
