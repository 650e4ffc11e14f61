// Native pair kernel for jamjax: eqns (1)-(2) over a jax-md OrderedSparse neighbour list, as an XLA FFI
// custom call (CPU). It computes exactly what jamjax.engine.pairs.contact_forces computes (the
// reference, pure jax.numpy) in one pass over the pair slots, where XLA:CPU needs several
// non-vectorised fusions and scatters. See jamjax/engine/native.py for the build, the Python binding and the
// contract; tests/test_native.py checks the two paths against each other.
//
// Inputs (leading batch dims allowed on every array, the same on all: vmap_method="broadcast_all"):
//   s (..., N, 3) fractional positions, v (..., N, 3) velocities, [w (..., N, 3) angular velocities],
//   box (..., 3) side lengths, idx (..., 2, M) int32 pairs (padding = N), [hist (..., M, 3) springs],
//   radius (..., N), body_mass (..., N), active (..., N) bool, [offset (..., N, 3): each sphere's
//   position relative to its body's centre, for the virial's branch vector; spheres: none],
//   law (..., 6) = [kn, kt, gamma_n, gamma_t, mu, dt]: traced values, one set per batch member, so
//   one compiled call serves every friction of a sweep.
// Outputs: force (..., N, 3), [torque (..., N, 3)], [hist_new (..., M, 3)], virial (..., 3) (per axis,
//   sum over contacts of force on idx[0] times the body-to-body branch vector), contacts (...) int32.
// [...]: optional; a 1-element placeholder (per batch member) stands for an absent array.
#include <cmath>
#include <cstdint>
#include <cstring>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Kept out of line: inlined into Impl, GCC drops the __restrict__ of these parameters and reloads the
// inputs after every store into force, torque and hist_out.
template <typename T, bool kFriction>
__attribute__((noinline)) void Pairs(int64_t B, int64_t N, int64_t M, const T* __restrict__ s, const T* __restrict__ v,
           const T* __restrict__ w, const T* __restrict__ box, const int32_t* __restrict__ idx,
           const T* __restrict__ hist, const T* __restrict__ radius, const T* __restrict__ mass,
           const bool* __restrict__ active, const T* __restrict__ offset, const T* __restrict__ law,
           T* __restrict__ force, T* __restrict__ torque, T* __restrict__ hist_out, T* __restrict__ virial,
           int32_t* __restrict__ contacts) {
  for (int64_t b = 0; b < B; ++b) {
    const T* lb = law + b * 6;
    const T kn = lb[0], kt = lb[1], gn = lb[2], gt = lb[3], mu = lb[4], dt = lb[5];
    const T inv_kt = T(1) / kt;
    const T* sb = s + b * N * 3;
    const T* vb = v + b * N * 3;
    const T* wb = kFriction ? w + b * N * 3 : nullptr;
    const T* Lb = box + b * 3;
    const int32_t* ib = idx + b * 2 * M;
    const int32_t* jb = ib + M;
    const T* rb = radius + b * N;
    const T* mb = mass + b * N;
    const bool* ab = active + b * N;
    T* fb = force + b * N * 3;
    T* tb = kFriction ? torque + b * N * 3 : nullptr;
    const T* ob = offset ? offset + b * N * 3 : nullptr;
    double vir[3] = {0.0, 0.0, 0.0};
    int32_t count = 0;
    std::memset(fb, 0, sizeof(T) * N * 3);
    if (kFriction) std::memset(tb, 0, sizeof(T) * N * 3);
    for (int64_t k = 0; k < M; ++k) {
      const int64_t i = ib[k], j = jb[k];
      T* hk = kFriction ? hist_out + b * M * 3 + 3 * k : nullptr;
      if (kFriction) hk[0] = hk[1] = hk[2] = T(0);  // a pair that does not touch forgets its spring
      if (i >= N || j >= N || i < 0 || j < 0) continue;  // padding slot
      // minimum image in fractional coordinates (jax-md periodic_general: mod(d + 1/2, 1) - 1/2)
      T d[3];
      for (int a = 0; a < 3; ++a) {
        T x = sb[3 * i + a] - sb[3 * j + a] + T(0.5);
        x = x - std::floor(x) - T(0.5);
        d[a] = x * Lb[a];
      }
      if (!(ab[i] && ab[j])) continue;
      const T ri = rb[i], rj = rb[j], rsum = ri + rj;
      const T r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
      if (!(r2 < rsum * rsum)) continue;  // not touching: no square root needed
      T n[3] = {T(1), T(0), T(0)};  // coincident centres: a fixed normal keeps the force finite
      T dist = T(0);
      if (r2 > T(0)) {
        dist = std::sqrt(r2);
        const T inv = T(1) / dist;
        n[0] = d[0] * inv;
        n[1] = d[1] * inv;
        n[2] = d[2] * inv;
      }
      const T delta = rsum - dist;
      if (!(delta > T(0))) continue;
      ++count;
      const T reff = ri * rj / rsum;
      const T poly = std::sqrt(delta * reff);
      const T mi = mb[i], mj = mb[j];
      const T meff = mi * mj / (mi + mj);
      const T vr[3] = {vb[3 * i] - vb[3 * j], vb[3 * i + 1] - vb[3 * j + 1], vb[3 * i + 2] - vb[3 * j + 2]};
      const T vn = vr[0] * n[0] + vr[1] * n[1] + vr[2] * n[2];
      const T fn = poly * (kn * delta - meff * gn * vn);
      T f[3] = {fn * n[0], fn * n[1], fn * n[2]};
      if (kFriction) {
        const T ws[3] = {ri * wb[3 * i] + rj * wb[3 * j], ri * wb[3 * i + 1] + rj * wb[3 * j + 1],
                         ri * wb[3 * i + 2] + rj * wb[3 * j + 2]};
        const T wxn[3] = {ws[1] * n[2] - ws[2] * n[1], ws[2] * n[0] - ws[0] * n[2], ws[0] * n[1] - ws[1] * n[0]};
        T vt[3], sh[3], damp[3], fs[3];
        const T* h0 = hist + b * M * 3 + 3 * k;
        for (int a = 0; a < 3; ++a) {
          vt[a] = vr[a] - vn * n[a] - wxn[a];
          sh[a] = h0[a] + vt[a] * dt;
        }
        const T shn = sh[0] * n[0] + sh[1] * n[1] + sh[2] * n[2];
        for (int a = 0; a < 3; ++a) {
          sh[a] = sh[a] - shn * n[a];
          damp[a] = meff * gt * vt[a];
          fs[a] = -poly * (kt * sh[a] + damp[a]);
        }
        const T fs2 = fs[0] * fs[0] + fs[1] * fs[1] + fs[2] * fs[2];
        const T cap = mu * std::fabs(fn);
        if (fs2 > cap * cap) {  // Coulomb cap: scale the force, reset the spring to match it
          const T scale = cap / std::sqrt(fs2);
          for (int a = 0; a < 3; ++a) {
            sh[a] = scale * (sh[a] + damp[a] * inv_kt) - damp[a] * inv_kt;
            fs[a] = fs[a] * scale;
          }
        }
        const T t[3] = {n[1] * fs[2] - n[2] * fs[1], n[2] * fs[0] - n[0] * fs[2], n[0] * fs[1] - n[1] * fs[0]};
        for (int a = 0; a < 3; ++a) {
          f[a] += fs[a];
          hk[a] = sh[a];
          tb[3 * i + a] -= ri * t[a];
          tb[3 * j + a] -= rj * t[a];
        }
      }
      for (int a = 0; a < 3; ++a) {
        fb[3 * i + a] += f[a];
        fb[3 * j + a] -= f[a];
        // contact virial per axis: force on i times the branch vector (centre-to-centre of the bodies)
        const T branch = ob ? d[a] - (ob[3 * i + a] - ob[3 * j + a]) : d[a];
        vir[a] += f[a] * branch;
      }
    }
    for (int a = 0; a < 3; ++a) virial[3 * b + a] = T(vir[a]);
    contacts[b] = count;
  }
}

// Shapes: N from radius (last dim), M from idx (last dim), B from the leading dims of radius.
template <typename Buf>
int64_t Leading(const Buf& buf, int trailing) {
  auto dims = buf.dimensions();
  int64_t b = 1;
  for (size_t a = 0; a + trailing < dims.size(); ++a) b *= dims[a];
  return b;
}

template <ffi::DataType DT, bool kFriction>
ffi::Error Impl(ffi::Buffer<DT> s, ffi::Buffer<DT> v, ffi::Buffer<DT> w, ffi::Buffer<DT> box,
                ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> hist, ffi::Buffer<DT> radius,
                ffi::Buffer<DT> mass, ffi::Buffer<ffi::PRED> active, ffi::Buffer<DT> offset, ffi::Buffer<DT> law,
                ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> torque, ffi::ResultBuffer<DT> hist_out,
                ffi::ResultBuffer<DT> virial, ffi::ResultBuffer<ffi::S32> contacts) {
  using T = ffi::NativeType<DT>;
  const auto rdims = radius.dimensions();
  const auto idims = idx.dimensions();
  if (rdims.size() < 1 || idims.size() < 2) return ffi::Error::InvalidArgument("jamjax hertz: bad ranks");
  const int64_t N = rdims[rdims.size() - 1], M = idims[idims.size() - 1];
  const int64_t B = Leading(radius, 1);
  if (s.element_count() != static_cast<size_t>(B * N * 3) || v.element_count() != s.element_count() ||
      idx.element_count() != static_cast<size_t>(B * 2 * M) || box.element_count() != static_cast<size_t>(B * 3) ||
      mass.element_count() != radius.element_count() || active.element_count() != radius.element_count())
    return ffi::Error::InvalidArgument("jamjax hertz: inconsistent shapes");
  if (kFriction && (w.element_count() != s.element_count() || hist.element_count() != static_cast<size_t>(B * M * 3)))
    return ffi::Error::InvalidArgument("jamjax hertz: inconsistent friction shapes");
  const bool with_offset = offset.element_count() == s.element_count();
  if (!with_offset && offset.element_count() != static_cast<size_t>(B))
    return ffi::Error::InvalidArgument("jamjax hertz: offset must be (..., N, 3) or a placeholder");
  if (virial->element_count() != static_cast<size_t>(B * 3) || contacts->element_count() != static_cast<size_t>(B))
    return ffi::Error::InvalidArgument("jamjax hertz: bad result shapes");
  if (law.element_count() != static_cast<size_t>(B * 6))
    return ffi::Error::InvalidArgument("jamjax hertz: law must be (..., 6) = kn, kt, gamma_n, gamma_t, mu, dt");
  Pairs<T, kFriction>(B, N, M, s.typed_data(), v.typed_data(), w.typed_data(), box.typed_data(), idx.typed_data(),
                      hist.typed_data(), radius.typed_data(), mass.typed_data(), active.typed_data(),
                      with_offset ? offset.typed_data() : nullptr, law.typed_data(), force->typed_data(), torque->typed_data(),
                      hist_out->typed_data(), virial->typed_data(), contacts->typed_data());
  return ffi::Error::Success();
}

}  // namespace

#define JAMJAX_BIND(DT)                                                                                    \
  ffi::Ffi::Bind()                                                                                       \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<ffi::S32>>()                                                                      \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<ffi::PRED>>()                                                                     \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<ffi::S32>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzF64, (Impl<ffi::F64, false>), JAMJAX_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzF32, (Impl<ffi::F32, false>), JAMJAX_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzHistoryF64, (Impl<ffi::F64, true>), JAMJAX_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzHistoryF32, (Impl<ffi::F32, true>), JAMJAX_BIND(ffi::F32));
