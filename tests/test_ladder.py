"""The frictional-sphere ladder's parts: contact numbers without rattlers, the p -> 0 extrapolation, and
decompression of a jammed state to a lower target pressure."""

import numpy as np
import pytest

from jamjax.workflows import ladder


def _fcc(cells: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """An fcc crystal of ``cells``^3 cubic cells whose nearest neighbours sit ``spacing`` apart."""
    a = spacing * np.sqrt(2.0)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return ((g[:, None, :] + base[None]) * a).reshape(-1, 3), np.full(3, cells * a)


def test_a_compressed_crystal_has_twelve_contacts_and_no_rattler():
    x, box = _fcc(3, 0.999)
    z, rattlers = ladder.contact_numbers(x, np.full(len(x), 0.5), box, frictional=False)
    assert z == pytest.approx(12.0) and rattlers == 0
    # expanded: nothing touches
    z, rattlers = ladder.contact_numbers(x * 1.002, np.full(len(x), 0.5), box * 1.002, frictional=True)
    assert z == 0.0 and rattlers == len(x)


def test_rattlers_are_removed_until_none_is_left():
    x, box = _fcc(3, 0.999)
    r = np.full(len(x), 0.5)
    r[0] = 0.45  # a small sphere in its cage touches nothing
    z, rattlers = ladder.contact_numbers(x, r, box, frictional=False)
    assert rattlers == 1
    # its twelve neighbours each lost one contact: 2 * (contacts of the crystal minus 12) / (N - 1)
    assert z == pytest.approx(2 * (6 * len(x) - 12) / (len(x) - 1))


def test_extrapolation_recovers_the_intercept_and_refuses_bad_input():
    p = np.array([4e-5, 1e-5, 2.5e-6, 6.25e-7])
    phi0, se = ladder.extrapolate(p, 0.6 + 3.0 * p ** (2 / 3), 2 / 3)
    assert phi0 == pytest.approx(0.6, abs=1e-12) and se < 1e-10
    noisy = 0.6 + 3.0 * p ** (2 / 3) + np.array([1e-4, -1e-4, 1e-4, -1e-4])
    phi0, se = ladder.extrapolate(p, noisy, 2 / 3)
    assert abs(phi0 - 0.6) < 3e-4 and se > 0
    with pytest.raises(ValueError, match="two finite"):
        ladder.extrapolate(p, [0.6, np.nan, 0.6, 0.6], 2 / 3)
    with pytest.raises(ValueError, match="two finite"):
        ladder.extrapolate([1e-5], [0.6], 2 / 3)


def test_decompression_relaxes_to_the_lower_pressure_and_keeps_the_springs(jammed64):
    eng, res, st = jammed64
    assert all(res.converged)
    p_star = eng.protocol.p_target
    with pytest.raises(ValueError, match="positive pressure"):
        ladder.with_target_pressure(eng, st, 0.0)
    low = ladder.with_target_pressure(eng, st, p_star / 4)
    assert np.allclose(np.asarray(low.params.p_target), p_star / 4) and not np.asarray(low.done).any()
    np.testing.assert_array_equal(np.asarray(low.hist), np.asarray(st.hist))  # friction's memory is kept
    np.testing.assert_array_equal(np.asarray(low.params.contact.mu), np.asarray(st.params.contact.mu))
    (rec,) = ladder.decompress(eng, st, [p_star / 4])
    assert all(rec["converged"]) and rec["p_target"] == p_star / 4
    assert all(after < before for after, before in zip(rec["phi"], res.phi_J))  # it expanded
    assert all(z > 0 for z in rec["z"])
