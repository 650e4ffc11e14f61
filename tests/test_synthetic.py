"""Synthetic CT stacks (jamjax.physical.synthetic): ground truth consistency, shapes, determinism."""

import math

import numpy as np
import pytest

from jamjax.physical import synthetic


def test_ground_truth_is_consistent():
    s = synthetic.synthetic_stack((40, 40, 40), seed=3, n_candidates=16, noise_std=0.0, blur_sigma_vox=0.0)
    n = s.labels.max()
    assert n == len(s.diameters_um) == len(s.cut) >= 3
    # whole grains: voxel count in the stack equals the stored diameter's sphere volume
    counts = np.bincount(s.labels.ravel(), minlength=n + 1)[1:]
    d_vox = (6 * counts / math.pi) ** (1 / 3)
    whole = ~s.cut
    np.testing.assert_allclose(d_vox[whole] * s.voxel_size_um, s.diameters_um[whole], rtol=1e-12)
    assert np.all(d_vox[s.cut] * s.voxel_size_um < s.diameters_um[s.cut])
    # without blur and noise, the image is exactly two grey levels split by the labels
    assert set(np.unique(s.image[s.labels > 0])) == {round(synthetic.MATERIAL_LEVEL * 255)}
    assert set(np.unique(s.image[s.labels == 0])) == {round(synthetic.PORE_LEVEL * 255)}
    # grains lie inside the cylinder
    zz, yy, xx = np.nonzero(s.labels)
    c = 0.5 * (np.array(s.labels.shape[1:]) - 1)
    assert np.max(np.hypot(yy - c[0], xx - c[1])) <= s.cylinder_radius_vox + 1e-9
    assert 0.1 < s.packing_fraction < 0.64


def test_deterministic_and_seed_dependent():
    a = synthetic.synthetic_stack((24, 40, 40), seed=5, n_candidates=4)
    b = synthetic.synthetic_stack((24, 40, 40), seed=5, n_candidates=4)
    c = synthetic.synthetic_stack((24, 40, 40), seed=6, n_candidates=4)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
    assert not np.array_equal(a.labels, c.labels)


@pytest.mark.parametrize("d", [9.0, 16.0])
def test_render_volume_matches_target(d):
    rng = np.random.default_rng(0)
    shape = synthetic.GrainShape.random(rng, roughness=0.15)
    m = shape.render(d)
    d_eq = (6 * m.sum() / math.pi) ** (1 / 3)
    assert d_eq == pytest.approx(d, rel=0.05)
    # zero roughness gives a digitised sphere
    sph = synthetic.GrainShape.random(rng, roughness=0.0).render(d)
    assert (6 * sph.sum() / math.pi) ** (1 / 3) == pytest.approx(d, rel=0.05)
    assert abs(sph.shape[0] - d) <= 2


def test_lognormal_sampling():
    rng = np.random.default_rng(0)
    x = synthetic.sample_lognormal_diameters(rng, 20000, 200.0, 0.3, 100.0, 400.0)
    assert x.min() >= 100 and x.max() <= 400
    assert np.median(x) == pytest.approx(200.0, rel=0.02)
    with pytest.raises(ValueError):
        synthetic.sample_lognormal_diameters(rng, 3, 50.0, 0.3, 100.0, 400.0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="too small"):
        synthetic.synthetic_stack((4, 40, 40))
    with pytest.raises(ValueError, match="does not fit"):
        synthetic.synthetic_stack((40, 20, 20), d50_um=400.0)
