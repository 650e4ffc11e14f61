"""The native pair kernel (jamjax/csrc/hertz.cc) against the pure-JAX law it replaces."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenes import FAST, SEED

from jamjax._jaxmd import space
from jamjax.engine import ContactParams, Engine, Protocol, System, native, random_insertion
from jamjax.engine.pairs import contact_forces

pytestmark = pytest.mark.skipif(not native.available()[0], reason=f"native kernel: {native.available()[1]}")

LAW = ContactParams.from_material(E=1.0, nu=0.3, gamma_n=0.3, mu=0.4)


def dense_pairs(n=80, phi=0.62, seed=0, dtype=jnp.float64):
    """A random state squeezed affinely to ``phi``: many contacts, some deep, plus padding slots."""
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.35, 0.6, n)
    s, L = random_insertion(radii, 0.3, rng)
    box = jnp.asarray(L * (0.3 / phi) ** (1 / 3), dtype)
    x = s * np.asarray(box)
    d = x[:, None] - x[None]
    d -= np.round(d / np.asarray(box)) * np.asarray(box)
    i, j = np.nonzero(np.triu(np.linalg.norm(d, axis=-1) < 1.4 * (radii[:, None] + radii[None]), 1))
    pad = 17
    idx = jnp.asarray(np.stack([np.r_[i, np.full(pad, n)], np.r_[j, np.full(pad, n)]]), jnp.int32)
    m = idx.shape[1]
    cast = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    return dict(
        s=cast(s),
        vel=cast(rng.normal(0, 0.05, (n, 3))),
        omega=cast(rng.normal(0, 0.2, (n, 3))),
        box=box,
        idx=idx,
        hist=cast(rng.normal(0, 0.02, (m, 3))),
        radius=cast(radii),
        body_mass=cast(rng.uniform(0.5, 2.0, n)),
    )


def both(args, law=LAW, dt=0.01, friction=True, **kw):
    disp, _ = space.periodic_general(jnp.ones(3), fractional_coordinates=True)  # what the engine uses
    call = lambda fn: fn(  # noqa: E731
        disp,
        args["s"],
        args["vel"],
        args["omega"],
        args["box"],
        args["idx"],
        args["hist"] if friction else None,
        args["radius"],
        args["body_mass"],
        law,
        dt,
        friction,
        **kw,
    )
    return call(contact_forces), jax.jit(lambda: call(native.contact_forces_native))()


def assert_same(ref, out, rtol):
    for name, a, b in zip(("force", "torque", "hist", "virial", "contacts"), ref, out):
        if a is None:
            assert b is None, name
            continue
        a, b = np.asarray(a, float), np.asarray(b, float)
        assert np.all(np.isfinite(b)), name
        np.testing.assert_allclose(b, a, rtol=rtol, atol=rtol * max(np.max(np.abs(a)), 1e-30), err_msg=name)


@pytest.mark.parametrize("friction", [True, False])
@pytest.mark.parametrize("dtype,rtol", [(jnp.float64, 1e-11), (jnp.float32, 2e-4)])
def test_native_equals_jax_law(friction, dtype, rtol):
    args = dense_pairs(dtype=dtype)
    ref, out = both(args, friction=friction)
    assert int(ref[4]) > 50  # many touching pairs, so the comparison means something
    assert_same(ref, out, rtol)
    if friction:  # touching pairs carry their springs (not all forgotten)
        assert np.any(np.abs(np.asarray(out[2])) > 0)


def test_native_offsets_active_mask_and_vmap():
    args = dense_pairs(seed=3)
    n = args["s"].shape[0]
    rng = np.random.default_rng(5)
    offset = jnp.asarray(rng.normal(0, 0.2, (n, 3)))
    active = jnp.asarray(rng.random(n) > 0.2)
    ref, out = both(args, offset=offset, active=active)
    assert_same(ref, out, 1e-11)
    # a batch of three different states in one vmapped call equals each member alone
    states = [dense_pairs(seed=k) for k in (0, 1, 2)]
    m = min(st["idx"].shape[1] for st in states)
    states = [dict(st, idx=st["idx"][:, :m], hist=st["hist"][:m]) for st in states]
    stack = {k: jnp.stack([st[k] for st in states]) for k in states[0]}

    def one(s, v, w, box, idx, hist, r, bm):
        return native.contact_forces_native(None, s, v, w, box, idx, hist, r, bm, LAW, 0.01, True)

    batched = jax.jit(jax.vmap(one))(
        *(stack[k] for k in ("s", "vel", "omega", "box", "idx", "hist", "radius", "body_mass"))
    )
    for b, st in enumerate(states):
        ref, _ = both(st)
        assert_same(ref, [x[b] for x in batched], 1e-11)


@pytest.mark.parametrize("case", ["coincident", "touching", "huge_overlap", "mu0", "mu10", "stiff"])
def test_native_hard_cases_finite_and_equal(case):
    law = {
        "mu0": dataclasses.replace(LAW, mu=0.0),
        "mu10": dataclasses.replace(LAW, mu=10.0),
        "stiff": ContactParams.from_material(E=1e7, nu=0.3, gamma_n=0.3, mu=0.4),
    }.get(case, LAW)
    gap = {"coincident": 0.0, "touching": 1.0, "huge_overlap": 0.05}.get(case, 0.97)
    s = jnp.array([[0.5, 0.5, 0.5], [0.5 + gap / 8.0, 0.5, 0.5]])
    args = dict(
        s=s,
        vel=jnp.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.2]]),
        omega=jnp.array([[1.0, 0, 0], [0, 0, 2.0]]),
        box=jnp.full(3, 8.0),
        idx=jnp.array([[0], [1]], jnp.int32),
        hist=jnp.array([[0.0, 0.01, 0.0]]),
        radius=jnp.array([0.5, 0.5]),
        body_mass=jnp.ones(2),
    )
    ref, out = both(args, law=law)
    assert_same(ref, out, 1e-12)
    if case == "touching":
        assert int(out[4]) == 0 and np.all(np.asarray(out[0]) == 0)


def test_engine_native_and_jax_kernels_agree():
    """A few thousand steps of the fast scene: same trajectory to rounding, then the same outcome."""
    runs = {}
    for kernel in ("native", "jax"):
        eng = Engine(System(n=64, mu=0.2), FAST, chunk=500, kernel=kernel)
        assert eng.kernel == kernel
        st = eng.init(2, seed=SEED)
        st, _, _ = eng.advance(st, 1500)
        runs[kernel] = st
    a, b = runs["native"], runs["jax"]
    np.testing.assert_allclose(np.asarray(a.box), np.asarray(b.box), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(a.dof.s), np.asarray(b.dof.s), rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(a.pressure), np.asarray(b.pressure), rtol=1e-6, atol=1e-14)
    assert np.array_equal(np.asarray(a.contacts), np.asarray(b.contacts))


def test_clump_engine_native_and_jax_agree():
    from jamjax.grains import GrainLibrary, build_grain, lattice_packing, library_engine

    p = lattice_packing(cells=4, kind="fcc", jitter=0.05, seed=0)
    lib = GrainLibrary([build_grain("sphere", d_sp=0.34, packing=p, centre=[2.8, 2.8, 2.8], seed=k) for k in range(3)])
    states = {}
    for kernel in ("native", "jax"):
        model, eng = library_engine(
            lib, System(n=10, mu=0.3), 1, seed=2, protocol=Protocol(phi_init=0.1, rate=1e-3), kernel=kernel
        )
        assert eng.kernel == kernel
        st = eng.init(1, seed=2)
        st, _, _ = eng.advance(st, 600)
        states[kernel] = st
    a, b = states["native"], states["jax"]
    assert int(a.contacts[0]) > 0
    np.testing.assert_allclose(np.asarray(a.box), np.asarray(b.box), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(a.pressure), np.asarray(b.pressure), rtol=1e-6, atol=1e-14)
    assert np.array_equal(np.asarray(a.contacts), np.asarray(b.contacts))


def test_bad_kernel_and_missing_compiler_are_clear_errors(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="kernel must be"):
        Engine(System(n=64), kernel="fortran")
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(native.NativeBuildError, match="kernel='jax'"):
        native.build(tmp_path / "cache")


def test_kernel_choice_off_cpu(monkeypatch):
    """On a GPU/TPU backend 'auto' runs the XLA law and an explicit 'native' is refused."""
    import jamjax.engine.pairs as pairs

    monkeypatch.setattr(pairs.jax, "default_backend", lambda: "gpu")
    assert pairs.pick_kernel("auto") == ("jax", contact_forces)
    with pytest.raises(ValueError, match="CPU only"):
        pairs.pick_kernel("native")


def test_native_takes_traced_coefficients_per_batch_member():
    """The coefficients are a traced buffer: one vmapped call with a different mu (and stiffness) per
    member equals the pure-JAX law member by member, and needs no recompile for new values."""
    args = dense_pairs(seed=4)
    laws = [dataclasses.replace(LAW, mu=m, kn=LAW.kn * f) for m, f in ((0.05, 1.0), (0.4, 1.3), (2.0, 0.7))]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *laws)

    def one(law):
        a = args
        return native.contact_forces_native(None, a["s"], a["vel"], a["omega"], a["box"], a["idx"], a["hist"],
                                            a["radius"], a["body_mass"], law, 0.01, True)  # fmt: skip

    f = jax.jit(jax.vmap(one))
    batched = f(stacked)
    for b, law in enumerate(laws):
        ref, _ = both(args, law=law)
        assert_same(ref, [x[b] for x in batched], 1e-11)
    f(jax.tree_util.tree_map(lambda x: x * 1.01, stacked))
    assert f._cache_size() == 1


def test_unwritable_cache_falls_back_to_the_jax_law(tmp_path):
    """$JAMJAX_CACHE under a regular file: the kernel cannot be built or cached there. 'auto' warns and runs
    the pure-JAX law (the result says so); an explicit 'native' is a clear error, not a crash."""
    import subprocess
    import sys

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    code = (
        "import warnings, jamjax as jj\n"
        "from jamjax.engine.native import NativeBuildError\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    eng = jj.Engine(jj.System(n=64))\n"
        "print(eng.kernel, any('not available' in str(x.message) for x in w))\n"
        "try:\n"
        "    jj.Engine(jj.System(n=64), kernel='native')\n"
        "except (NativeBuildError, OSError) as e:\n"
        "    print('refused', type(e).__name__)\n"
    )
    env = {**__import__("os").environ, "JAMJAX_CACHE": str(blocker / "cache")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["jax", "True", "refused", "NativeBuildError"]


@pytest.mark.parametrize("friction", [True, False])
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_helper_thread_changes_nothing_but_the_wall(friction, dtype):
    """The kernel sums each call in two fixed halves: with the helper thread running the second half on
    another core (or wherever it may run), every output is bitwise what the calling thread alone gives,
    for one state and for a vmapped batch (padding slots in the middle of a list included)."""
    args = dense_pairs(n=120, dtype=dtype)
    n = args["s"].shape[0]
    assert int(np.sum(np.asarray(args["idx"][0]) < n)) >= 2 * n  # dense enough that the kernel splits the list
    holes = dict(args, idx=args["idx"].at[:, 5:9].set(n))  # padding before the end: the split is uneven, still right

    def call(a):
        return jax.jit(lambda: native.contact_forces_native(
            None, a["s"], a["vel"], a["omega"], a["box"], a["idx"], a["hist"] if friction else None, a["radius"],
            a["body_mass"], LAW, 0.01, friction))()  # fmt: skip

    def batch():
        st = [dense_pairs(n=120, seed=k, dtype=dtype) for k in (0, 1, 2)]
        m = min(x["idx"].shape[1] for x in st)
        st = [dict(x, idx=x["idx"][:, :m], hist=x["hist"][:m]) for x in st]
        stack = {k: jnp.stack([x[k] for x in st]) for k in st[0]}
        one = lambda s, v, w, box, idx, hist, r, bm: native.contact_forces_native(  # noqa: E731
            None, s, v, w, box, idx, hist if friction else None, r, bm, LAW, 0.01, friction
        )
        return jax.jit(jax.vmap(one))(*(stack[k] for k in ("s", "vel", "omega", "box", "idx", "hist", "radius",
                                                             "body_mass")))  # fmt: skip

    def outputs():
        return [np.asarray(x) for r in (call(args), call(holes), batch()) for x in r if x is not None]

    alone = outputs()
    assert int(alone[4 if friction else 2]) > 50
    cores = sorted(__import__("os").sched_getaffinity(0)) if hasattr(__import__("os"), "sched_getaffinity") else []
    for core in ([cores[-1]] if cores else []) + [-1]:
        native.set_helper(core)
        try:
            for _ in range(3):  # switched on, used, and used again
                helped = outputs()
                assert len(helped) == len(alone)
                for a, b in zip(alone, helped):
                    np.testing.assert_array_equal(a, b)
        finally:
            native.set_helper(None)
    assert all(np.array_equal(a, b) for a, b in zip(alone, outputs()))  # and off again


def test_helper_refuses_a_core_that_does_not_exist():
    with pytest.raises(OSError, match="helper"):
        native.set_helper(100_000)
    native.set_helper(None)


@pytest.mark.skipif(__import__("platform").machine() not in ("x86_64", "AMD64"), reason="x86-64 build flags")
def test_vector_width_changes_no_bit(tmp_path, monkeypatch):
    """The law's loop is vectorised for the build machine (``-march=native``); built for plain x86-64 instead
    (two doubles per instruction at most), every output is bitwise the same: no contraction into fused
    multiply-adds, and vector square roots and divisions round as scalar ones."""
    import ctypes

    monkeypatch.setattr(native, "_arch_flags", lambda: ["-march=x86-64", "-ffp-contract=off", "-fno-math-errno"])
    so = ctypes.cdll.LoadLibrary(str(native.build(tmp_path)))
    plain = {k: f"{v}_plain_x86_64" for k, v in native._TARGETS.items()}
    for k, name in plain.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(so, native._TARGETS[k])), platform="cpu")

    def run(a, friction):
        return [np.asarray(x) for x in native.contact_forces_native(
            None, a["s"], a["vel"], a["omega"], a["box"], a["idx"], a["hist"] if friction else None, a["radius"],
            a["body_mass"], LAW, 0.01, friction) if x is not None]  # fmt: skip

    for dtype in (jnp.float64, jnp.float32):
        args = dense_pairs(n=120, dtype=dtype)
        for friction in (True, False):
            wide = run(args, friction)
            with monkeypatch.context() as m:
                m.setattr(native, "_TARGETS", plain)
                narrow = run(args, friction)
            assert int(wide[-1]) > 50  # many contacts
            for a, b in zip(wide, narrow):
                np.testing.assert_array_equal(a, b)
