"""Engine states to files: extended XYZ for viewers (OVITO, ASE), packing_spheres."""

import numpy as np
import pytest

from jamjax.engine.io import SPECIES, packing_spheres, write_xyz


def test_write_xyz(tmp_path):
    pos = np.array([[0.0, 1.0, 2.0], [3.5, 4.0, 5.0], [1.0, 1.0, 1.0]])
    p = write_xyz(tmp_path / "a.xyz", pos, [6.0, 7.0, 8.0], grain_id=[0, 0, 1])
    lines = p.read_text().splitlines()
    assert lines[0] == "3" and 'Lattice="6 0 0 0 7 0 0 0 8"' in lines[1] and "grain_id:I:1" in lines[1]
    back = np.array([[float(v) for v in ln.split()[1:4]] for ln in lines[2:]])
    assert np.array_equal(back, pos) and [int(ln.split()[-1]) for ln in lines[2:]] == [0, 0, 1]
    with pytest.raises(ValueError):
        write_xyz(tmp_path / "b.xyz", pos[:, :2], 5.0)


def test_packing_spheres_drops_padding_and_scales():
    from types import SimpleNamespace

    import jax.numpy as jnp

    # 2 realizations, 2 grains x 3 slots; grain 1 of realization 0 has one padding slot
    s = jnp.array([[[0.1, 0.2, 0.3]] * 6, [[0.5, 0.5, 0.5]] * 6])
    active = jnp.array([[True] * 5 + [False], [True] * 6])
    state = SimpleNamespace(dof=SimpleNamespace(s=s, active=active), box=jnp.array([[2.0, 4.0, 8.0], [1.0, 1.0, 1.0]]))

    class M:
        n_bodies = 2

        def contact_positions(self, dof, box):
            return dof.s

    import jax

    jax.tree_util.register_pytree_node(
        SimpleNamespace,
        lambda n: (list(vars(n).values()), list(vars(n))),
        lambda k, v: SimpleNamespace(**dict(zip(k, v))),
    )
    pos, box, ids = packing_spheres(state, M(), 0)
    assert pos.shape == (5, 3) and np.allclose(pos[0], [0.2, 0.8, 2.4]) and list(ids) == [0, 0, 0, 1, 1]
    assert np.allclose(box, [2, 4, 8])


def test_xyz_round_trips_through_ase(tmp_path):
    ase_io = pytest.importorskip("ase.io")
    pos = np.array([[0.25, 1.0, 2.0], [3.5, 4.0, 5.5]])
    p = write_xyz(tmp_path / "c.xyz", pos, [6.0, 7.0, 8.0], grain_id=[3, 4], radius=[0.5, 0.6])
    atoms = ase_io.read(p, format="extxyz")
    assert atoms.get_chemical_symbols() == [SPECIES, SPECIES]  # a dummy species, not an element
    np.testing.assert_allclose(atoms.get_positions(), pos)
    np.testing.assert_allclose(atoms.cell.lengths(), [6.0, 7.0, 8.0])
    assert list(atoms.arrays["grain_id"]) == [3, 4]
    np.testing.assert_allclose(atoms.arrays["radius"], [0.5, 0.6])
    assert all(atoms.pbc)
