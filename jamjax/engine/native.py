"""The native pair kernel: eqns (1)-(2) over the neighbour list as one XLA FFI custom call on CPU.

Why: on CPU, XLA compiles :func:`jamjax.engine.pairs.contact_forces` (the pure ``jax.numpy`` law)
into a dozen non-vectorised fusions over ``(M, 3)`` pair arrays that each recompute parts of the
geometry, plus four scatters, most of a step (docs/reports/benchmarks.md). The kernel in
``csrc/hertz.cc`` does the same arithmetic over the pair slots in blocks (the law vectorised for the
build machine's CPU), so the two agree to rounding (``tests/test_native.py``).

What stays in JAX: everything else: ``jax_md.space`` and ``jax_md.partition`` build and rebuild the
neighbour list, the history remap, integration, the controller, ``vmap`` over realizations (the call
is batched with ``vmap_method="broadcast_all"``; the kernel loops over the batch). The contact
coefficients and the time step are a traced buffer, not attributes, so they can vary per batch
member and across calls without a new compile.

Derivatives: an FFI call has no derivative of its own, so :func:`contact_forces_native` is a
``jax.custom_jvp`` whose value is the C++ call and whose tangent is the JVP of the pure-JAX law at the
same arguments (the same arithmetic, so the same derivative). ``jax.grad``, ``jax.jacrev`` and
``jax.hessian`` follow from it (JAX linearises and transposes the rule), under ``jit`` and ``vmap``.
The tangent runs on :func:`minimum_image`, the kernel's minimum image with the plain derivative in the
fractional positions.

Build: the first use compiles the C++ source with the system C++ compiler (``$CXX`` or ``g++``)
against the FFI headers shipped with jaxlib, into ``$JAMJAX_CACHE`` (default ``~/.cache/jamjax``),
keyed by a hash of the source, the compiler, its flags, the CPU's features (the build targets the
machine it runs on: ``-march=native``) and jaxlib's version, once per machine. ``make install``
does it ahead of time (``python -m jamjax.engine.native``).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp

from .._cache import cache_dir

__all__ = ["available", "build", "load", "contact_forces_native", "minimum_image", "set_helper", "NativeBuildError"]

_SRC = Path(__file__).with_name("csrc") / "hertz.cc"
_TARGETS = {
    (False, "float64"): "JamjaxHertzF64",
    (False, "float32"): "JamjaxHertzF32",
    (True, "float64"): "JamjaxHertzHistoryF64",
    (True, "float32"): "JamjaxHertzHistoryF32",
}


class NativeBuildError(RuntimeError):
    """The native kernel could not be compiled or loaded (the message says why and what to do)."""


def _compiler() -> str:
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")
    if not cxx:
        raise NativeBuildError(
            "no C++ compiler found (set $CXX, or install g++: `apt install g++`); "
            "or run the pure-JAX law with Engine(..., kernel='jax') / `--kernel jax` "
            "(the same law, slower per step on CPU)"
        )
    return cxx


def _arch_flags() -> list[str]:
    """The flags that decide the generated code: the build machine's own vector width on x86-64 (the
    law's loop runs 8 doubles at a time where AVX-512 is there), no fused multiply-add contraction and
    no ``errno`` from ``sqrt``, so that the vector loop rounds exactly as the scalar law does."""
    native = ["-march=native"] if platform.machine() in ("x86_64", "AMD64") else []
    return [*native, "-ffp-contract=off", "-fno-math-errno"]


def _cpu_id() -> str:
    """What ``-march=native`` sees: the CPU's feature flags (Linux), else the processor's name; part of
    the build's cache key, so a cache folder shared by machines of different CPUs holds one build each."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.split(":")[0].strip() in ("flags", "Features"):
                    return line.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cache_dir() -> Path:
    return cache_dir("native")


def build(cache_dir: Path | None = None) -> Path:
    """Compile the kernel into ``cache_dir`` unless a build of this source is already there."""
    import jaxlib

    cxx = _compiler()
    src = _SRC.read_bytes()
    parts = (cxx, " ".join(_arch_flags()), _cpu_id(), jaxlib.__version__, sys.platform)
    key = hashlib.sha256(src + "\0".join(parts).encode()).hexdigest()[:16]
    lib = (_cache_dir() if cache_dir is None else Path(cache_dir)) / key / "libjamjax_hertz.so"
    if lib.exists():
        return lib
    try:
        lib.parent.mkdir(parents=True, exist_ok=True)
        tmpdir = tempfile.TemporaryDirectory(dir=lib.parent)
    except OSError as e:
        raise NativeBuildError(
            f"cannot write the native kernel under {lib.parent} ({e}); point $JAMJAX_CACHE at a writable "
            "folder, or use Engine(..., kernel='jax') / `--kernel jax`"
        ) from e
    with tmpdir as tmp:
        out = Path(tmp) / lib.name
        cmd = [
            cxx,
            "-O3",
            "-std=c++17",
            "-shared",
            "-fPIC",
            "-pthread",  # the helper thread (older glibc keeps pthreads in a library of its own)
            "-Wno-attributes",
            "-Wno-return-type",
            *_arch_flags(),
            f"-I{jax.ffi.include_dir()}",
            str(_SRC),
            "-o",
            str(out),
        ]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as e:
            raise NativeBuildError(
                f"cannot run the C++ compiler {cxx!r} ({e}); set $CXX or install g++, or use "
                "Engine(..., kernel='jax') / `--kernel jax`"
            ) from e
        if proc.returncode != 0:
            raise NativeBuildError(
                f"compiling the native pair kernel failed ({' '.join(cmd)}):\n"
                f"{proc.stderr[-3000:]}\nUse Engine(..., kernel='jax') / `--kernel jax` "
                "to run the pure-JAX law instead."
            )
        os.replace(out, lib)  # atomic: concurrent first uses never load a half-written file
    return lib


_LOADED: dict = {}  #: the loaded library (ctypes), once :func:`load` has run


@lru_cache(maxsize=1)
def load() -> Path:
    """Build (once per machine, cached) and register the kernel with XLA; returns the library's path."""
    lib = build()
    try:
        so = ctypes.cdll.LoadLibrary(str(lib))
    except OSError as e:
        raise NativeBuildError(f"loading {lib} failed: {e}; delete it to rebuild, or use kernel='jax'") from e
    for name in _TARGETS.values():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(so, name)), platform="cpu")
    so.JamjaxSetHelper.argtypes = [ctypes.c_int, ctypes.c_int]
    so.JamjaxSetHelper.restype = ctypes.c_int
    _LOADED["so"] = so
    return lib


def set_helper(core: int | None) -> None:
    """Let a second thread of this process run half of every kernel call (``core``: the core it runs on;
    ``-1``: wherever the calling thread may run), or stop it (``None``, the default state).

    The kernel always sums each call in the same two halves, so the results are the same, bit for bit,
    with or without the helper; only the wall time changes. While on, the helper spins between calls
    (a wake-up would cost more than a half): switch it on only where a core is otherwise idle, as the
    worker processes of :mod:`jamjax.engine.parallel` do when another worker's queue has run dry.
    Raises ``OSError`` when the helper cannot be pinned to ``core`` (it stays off).
    """
    load()
    on = core is not None
    err = _LOADED["so"].JamjaxSetHelper(int(on), -1 if core is None else int(core))
    if err:
        raise OSError(err, f"cannot run the kernel's helper thread on core {core}: {os.strerror(err)}")


@lru_cache(maxsize=1)
def available() -> tuple[bool, str]:
    """``(True, path)`` when the kernel builds and loads here, else ``(False, reason)``; the answer is
    kept, so a machine without a compiler tries (and the engine warns) once per process."""
    try:
        return True, str(load())
    except NativeBuildError as e:
        return False, str(e)
    except OSError as e:  # e.g. an unwritable cache folder: fall back to the pure-JAX law, never crash
        return False, f"cannot build or cache the kernel: {e}"


def contact_forces_native(
    displacement,
    s,
    vel,
    omega,
    box,
    idx,
    hist,
    radius,
    body_mass,
    params,
    dt,
    friction: bool,
    active=None,
    offset=None,
    damping: bool = True,
):
    """Drop-in for :func:`jamjax.engine.pairs.contact_forces` (same arguments and returns).

    ``displacement`` is not called: the kernel applies the minimum image of
    ``jax_md.space.periodic_general(fractional_coordinates=True)`` on a diagonal box itself. The
    contact coefficients and ``dt`` travel as one traced buffer, so vmapping over them (a friction
    sweep) needs no new compile. ``damping=False`` passes zero damping, which is what the pure-JAX
    path computes without the damping terms.

    Differentiable (``jax.jvp``, ``jax.grad``, ``jax.jacfwd``/``jacrev``, ``jax.hessian``, under
    ``jit`` and ``vmap``) with respect to every floating-point argument: positions, velocities,
    angular velocities, springs, box, radii, masses, offsets, the coefficients in ``params`` and
    ``dt``. The value is the C++ call; the derivative is that of the pure-JAX law, the same
    arithmetic (see :func:`_kernel_jvp`), on the minimum image of :func:`minimum_image`: the plain
    derivative in the fractional positions (the one finite differences see), not jax-md's real-space
    convention. ``idx``, ``active`` and the contact count are integers or
    booleans and carry no tangent; ``friction`` and ``damping`` are static structure.
    """
    del displacement
    load()
    dtype = s.dtype
    n = s.shape[0]
    cast = lambda x: None if x is None else jnp.asarray(x, dtype)  # noqa: E731
    radius = jnp.broadcast_to(cast(radius), (n,))
    body_mass = jnp.broadcast_to(cast(body_mass), (n,))
    active = jnp.ones(n, bool) if active is None else jnp.asarray(active, bool)
    box = jnp.broadcast_to(cast(box), (3,))
    # one dtype throughout, so that the tangents of the law have the dtypes of the kernel's outputs
    params = jax.tree_util.tree_map(cast, params)
    args = (cast(vel), cast(omega) if friction else None, box, jnp.asarray(idx, jnp.int32))
    hist = cast(hist) if friction else hist
    return _kernel(bool(friction), bool(damping), s, *args, hist, radius, body_mass, params, cast(dt), active,
                   cast(offset))  # fmt: skip


@partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _kernel(friction, damping, s, vel, omega, box, idx, hist, radius, body_mass, params, dt, active, offset):
    """The FFI call on normalised arguments (one dtype, ``box`` (3,), ``radius``/``body_mass``/``active`` (N,))."""
    dtype = s.dtype
    name = "float64" if dtype == jnp.float64 else "float32"
    n, m = s.shape[0], idx.shape[1]
    zero = jnp.zeros((), dtype)
    gn, gt = (params.gamma_n, params.gamma_t) if damping else (zero, zero)
    law = jnp.stack([jnp.asarray(x, dtype) for x in (params.kn, params.kt, gn, gt, params.mu, dt)])
    one = jnp.zeros((1,), dtype)  # placeholder for an absent array
    sds = jax.ShapeDtypeStruct
    out = (
        sds((n, 3), dtype),
        sds((n, 3) if friction else (1,), dtype),
        sds((m, 3) if friction else (1,), dtype),
        sds((3,), dtype),
        sds((), jnp.int32),
    )
    call = jax.ffi.ffi_call(_TARGETS[(friction, name)], out, vmap_method="broadcast_all")
    f, tq, h_new, virial, contacts = call(
        s,
        vel,
        omega if friction else one,
        box,
        idx,
        hist if friction else one,
        radius,
        body_mass,
        active,
        one if offset is None else offset,
        law,
    )
    if not friction:
        return f, None, hist, virial, contacts
    return f, tq, h_new, virial, contacts


@_kernel.defjvp
def _kernel_jvp(friction, damping, primals, tangents):
    """Value from the C++ call, tangent from the pure-JAX law (``jax.jvp`` of
    :func:`jamjax.engine.pairs.contact_forces` at the same arguments, on the kernel's own geometry
    :func:`minimum_image`).

    The two compute the same function operation for operation (``tests/test_native.py``), so the law's
    derivative is the kernel's. Under ``jax.jvp`` XLA drops the parts of the law's value that the
    tangent does not need; under reverse mode JAX linearises and transposes this rule, so ``jax.grad``
    runs the kernel forward and the law's transposed tangent backward. Higher orders differentiate
    this rule again: the value through the kernel, the tangent through the (pure-JAX) law.
    """
    from .pairs import contact_forces

    out = _kernel(friction, damping, *primals)

    def law(s, vel, omega, box, idx, hist, radius, body_mass, params, dt, active, offset):
        return contact_forces(minimum_image, s, vel, omega, box, idx, hist, radius, body_mass, params, dt,
                              friction, active=active, offset=offset, damping=damping)  # fmt: skip

    _, tangent = jax.jvp(law, primals, tangents)
    return out, tangent


def minimum_image(ra, rb, box=1.0, **unused):
    """``r_a - r_b`` in real space from fractional positions on a diagonal periodic box: the geometry the
    kernel implements, with the plain derivative.

    The value is that of ``jax_md.space.periodic_general(fractional_coordinates=True)`` (the engine's
    displacement). Its derivative is not: jax-md's ``transform`` carries a custom JVP that passes a
    fractional tangent through without multiplying it by the box, so that ``jax.grad`` of an energy
    in fractional coordinates returns real-space forces. Chained through a trajectory held in
    fractional coordinates, that is off by the box side; here ``d(r_a - r_b) = box d(s_a - s_b) +
    (s_a - s_b) d box``, which is what finite differences see. Signature of a jax-md displacement
    (``box`` by keyword, other keywords ignored), so :func:`jamjax.engine.pairs.contact_forces` takes it.
    """
    del unused
    return (jnp.mod(ra - rb + 0.5, 1.0) - 0.5) * box


if __name__ == "__main__":  # `python -m jamjax.engine.native`: build now (make install), print where
    ok, msg = available()
    print(("native pair kernel: " if ok else "native pair kernel NOT available: ") + msg)
    sys.exit(0 if ok else 1)
