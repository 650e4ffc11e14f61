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
//
// Two halves: where a batch member's list holds at least two valid slots per sphere, its valid slots are
// split at the middle, each half sums its own forces, torques and virial, and the halves are added in a
// fixed order (sparser lists run in one pass). A helper thread (JamjaxSetHelper, off
// by default) may run the second half on another core; the arithmetic is the same either way, so the
// result does not depend on whether it did.
#include <atomic>
#include <cerrno>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <thread>
#include <vector>
#if defined(__linux__)
#include <pthread.h>
#include <sched.h>
#endif
#if defined(__x86_64__) || defined(_M_X64)
#include <immintrin.h>
#define JAMJAX_PAUSE() _mm_pause()
#else
#define JAMJAX_PAUSE() std::this_thread::yield()
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// One thread that runs the second half of a call when switched on. It spins while on (the wait between
// two halves is microseconds; a sleep and wake-up would cost more than the half) and sleeps while off.
// Allocated once and never freed: it outlives static destruction at process exit.
struct Helper {
  std::mutex m;
  std::condition_variable cv;
  std::atomic<bool> on{false};
  std::atomic<bool> busy{false};  // a call is using it (a second concurrent call runs both halves itself)
  std::atomic<uint64_t> posted{0}, done{0};
  void (*fn)(void*) = nullptr;
  void* ctx = nullptr;
  bool started = false;
#if defined(__linux__)
  pthread_t tid{};
#endif
};

Helper& TheHelper() {
  static Helper* h = new Helper;
  return *h;
}

void HelperLoop() {
  Helper& h = TheHelper();
  uint64_t seen = 0;
  for (;;) {
    const uint64_t p = h.posted.load(std::memory_order_acquire);
    if (p != seen) {
      seen = p;
      h.fn(h.ctx);
      h.done.store(p, std::memory_order_release);
      continue;
    }
    if (h.on.load(std::memory_order_relaxed)) {
      JAMJAX_PAUSE();
      continue;
    }
    std::unique_lock<std::mutex> lk(h.m);
    h.cv.wait(lk, [&] { return h.on.load() || h.posted.load() != seen; });
  }
}

// Kept out of line: inlined into its caller, GCC drops the __restrict__ of these parameters and reloads
// the inputs after every store into force, torque and hist_out.
// The slots [k0, k1) of one batch member; force and torque must be zero on entry, hist_out zero on the
// range's slots; the virial and the contact count of the range are returned in vir and count.
template <typename T, bool kFriction>
__attribute__((noinline)) void PairRange(int64_t N, int64_t k0, int64_t k1, const T* __restrict__ sb,
           const T* __restrict__ vb, const T* __restrict__ wb, const T* __restrict__ Lb,
           const int32_t* __restrict__ ib, const int32_t* __restrict__ jb, const T* __restrict__ h0b,
           const T* __restrict__ rb, const T* __restrict__ mb, const bool* __restrict__ ab,
           const T* __restrict__ ob, const T* __restrict__ lb, T* __restrict__ fb, T* __restrict__ tb,
           T* __restrict__ hb, double* __restrict__ vir, int32_t* __restrict__ count_out) {
  const T kn = lb[0], kt = lb[1], gn = lb[2], gt = lb[3], mu = lb[4], dt = lb[5];
  const T inv_kt = T(1) / kt;
  double v0 = 0.0, v1 = 0.0, v2 = 0.0;
  int32_t count = 0;
  for (int64_t k = k0; k < k1; ++k) {
    const int64_t i = ib[k], j = jb[k];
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
      const T* h0 = h0b + 3 * k;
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
      T* hk = hb + 3 * k;
      for (int a = 0; a < 3; ++a) {
        f[a] += fs[a];
        hk[a] = sh[a];
        tb[3 * i + a] -= ri * t[a];
        tb[3 * j + a] -= rj * t[a];
      }
    }
    // contact virial per axis: force on i times the branch vector (centre-to-centre of the bodies)
    T branch[3] = {d[0], d[1], d[2]};
    if (ob) {
      for (int a = 0; a < 3; ++a) branch[a] = d[a] - (ob[3 * i + a] - ob[3 * j + a]);
    }
    for (int a = 0; a < 3; ++a) {
      fb[3 * i + a] += f[a];
      fb[3 * j + a] -= f[a];
    }
    v0 += f[0] * branch[0];
    v1 += f[1] * branch[1];
    v2 += f[2] * branch[2];
  }
  vir[0] = v0;
  vir[1] = v1;
  vir[2] = v2;
  *count_out = count;
}

// The second half of one batch member, as the helper (or the calling thread) runs it.
template <typename T, bool kFriction>
struct Half {
  int64_t N, k0, k1;
  const T *s, *v, *w, *L;
  const int32_t *i, *j;
  const T *h0, *r, *m;
  const bool* a;
  const T *o, *law;
  T *f, *t, *h;  // f and t: this half's own buffers
  double vir[3];
  int32_t count;

  static void Run(void* p) {
    auto* x = static_cast<Half*>(p);
    std::memset(x->f, 0, sizeof(T) * x->N * 3);
    if (kFriction) std::memset(x->t, 0, sizeof(T) * x->N * 3);
    PairRange<T, kFriction>(x->N, x->k0, x->k1, x->s, x->v, x->w, x->L, x->i, x->j, x->h0, x->r, x->m, x->a, x->o,
                            x->law, x->f, x->t, x->h, x->vir, &x->count);
  }
};

// The valid slots of a list: those before its first padding slot (padding comes last in the engine's
// sorted lists; where it does not, the split below is only less even, never wrong). It depends on the
// pairs alone, not on the list's capacity, so neither do the halves nor the order of the sums.
inline int64_t ValidSlots(const int32_t* ib, const int32_t* jb, int64_t N, int64_t M) {
  int64_t lo = 0, hi = M;
  while (lo < hi) {
    const int64_t mid = lo + (hi - lo) / 2;
    const bool pad = ib[mid] >= N || jb[mid] >= N || ib[mid] < 0 || jb[mid] < 0;
    if (pad) hi = mid; else lo = mid + 1;
  }
  return lo;
}

// Lists with fewer valid slots than this per sphere (dilute states) run in one pass: the halves' extra
// buffers and their sum would cost more than a second core saves on so few pairs.
constexpr int64_t kSplitPerSphere = 2;

template <typename T, bool kFriction>
void Pairs(int64_t B, int64_t N, int64_t M, const T* s, const T* v, const T* w, const T* box, const int32_t* idx,
           const T* hist, const T* radius, const T* mass, const bool* active, const T* offset, const T* law,
           T* force, T* torque, T* hist_out, T* virial, int32_t* contacts) {
  thread_local std::vector<T> scratch;  // the second half's forces and torques
  const int64_t need = (kFriction ? 2 : 1) * N * 3;
  if (static_cast<int64_t>(scratch.size()) < need) scratch.resize(need);
  Helper& helper = TheHelper();
  for (int64_t b = 0; b < B; ++b) {
    const T* sb = s + b * N * 3;
    const T* vb = v + b * N * 3;
    const T* wb = kFriction ? w + b * N * 3 : nullptr;
    const T* Lb = box + b * 3;
    const int32_t* ib = idx + b * 2 * M;
    const int32_t* jb = ib + M;
    const T* h0b = kFriction ? hist + b * M * 3 : nullptr;
    const T* rb = radius + b * N;
    const T* mb = mass + b * N;
    const bool* ab = active + b * N;
    const T* ob = offset ? offset + b * N * 3 : nullptr;
    const T* lb = law + b * 6;
    T* fb = force + b * N * 3;
    T* tb = kFriction ? torque + b * N * 3 : nullptr;
    T* hb = kFriction ? hist_out + b * M * 3 : nullptr;
    if (kFriction) std::memset(hb, 0, sizeof(T) * M * 3);  // a pair that does not touch forgets its spring
    double vir0[3];
    int32_t count0 = 0;
    std::memset(fb, 0, sizeof(T) * N * 3);
    if (kFriction) std::memset(tb, 0, sizeof(T) * N * 3);
    const int64_t valid = ValidSlots(ib, jb, N, M);
    if (valid < kSplitPerSphere * N) {  // few pairs per sphere: halves would cost more than they save
      PairRange<T, kFriction>(N, 0, M, sb, vb, wb, Lb, ib, jb, h0b, rb, mb, ab, ob, lb, fb, tb, hb, vir0, &count0);
      for (int a = 0; a < 3; ++a) virial[3 * b + a] = T(vir0[a]);
      contacts[b] = count0;
      continue;
    }
    const int64_t mid = valid / 2;
    Half<T, kFriction> second{N, mid, M, sb, vb, wb, Lb, ib, jb, h0b, rb, mb, ab, ob, lb,
                              scratch.data(), kFriction ? scratch.data() + N * 3 : nullptr, hb, {0, 0, 0}, 0};
    bool expected = false;
    const bool handed = helper.on.load(std::memory_order_acquire) &&
                        helper.busy.compare_exchange_strong(expected, true, std::memory_order_acquire);
    uint64_t ticket = 0;
    if (handed) {
      helper.fn = &Half<T, kFriction>::Run;
      helper.ctx = &second;
      ticket = helper.posted.load(std::memory_order_relaxed) + 1;
      helper.posted.store(ticket, std::memory_order_release);
      { std::lock_guard<std::mutex> lk(helper.m); }  // a helper that was just switched off may be going to sleep
      helper.cv.notify_one();
    }
    PairRange<T, kFriction>(N, 0, mid, sb, vb, wb, Lb, ib, jb, h0b, rb, mb, ab, ob, lb, fb, tb, hb, vir0, &count0);
    if (handed) {
      while (helper.done.load(std::memory_order_acquire) != ticket) JAMJAX_PAUSE();
      helper.busy.store(false, std::memory_order_release);
    } else {
      Half<T, kFriction>::Run(&second);
    }
    for (int64_t q = 0; q < N * 3; ++q) fb[q] += second.f[q];
    if (kFriction)
      for (int64_t q = 0; q < N * 3; ++q) tb[q] += second.t[q];
    for (int a = 0; a < 3; ++a) virial[3 * b + a] = T(vir0[a] + second.vir[a]);
    contacts[b] = count0 + second.count;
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

// Switch the helper on (on != 0; core >= 0: pinned to that core, else where the calling thread may run)
// or off. Returns 0, or the error of pinning it (an errno value).
extern "C" int JamjaxSetHelper(int on, int core) {
  Helper& h = TheHelper();
  std::lock_guard<std::mutex> lk(h.m);
  if (on && !h.started) {
    std::thread th(HelperLoop);
#if defined(__linux__)
    h.tid = th.native_handle();
#endif
    th.detach();
    h.started = true;
  }
  int err = 0;
#if defined(__linux__)
  if (on) {
    cpu_set_t set;
    CPU_ZERO(&set);
    if (core >= CPU_SETSIZE) {
      err = EINVAL;
    } else if (core >= 0) {
      CPU_SET(core, &set);
    } else if (sched_getaffinity(0, sizeof(set), &set) != 0) {
      CPU_ZERO(&set);
    }
    if (!err && CPU_COUNT(&set) > 0) err = pthread_setaffinity_np(h.tid, sizeof(set), &set);
  }
#endif
  h.on.store(on != 0 && err == 0, std::memory_order_release);
  h.cv.notify_one();
  return err;
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzF64, (Impl<ffi::F64, false>), JAMJAX_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzF32, (Impl<ffi::F32, false>), JAMJAX_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzHistoryF64, (Impl<ffi::F64, true>), JAMJAX_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JamjaxHertzHistoryF32, (Impl<ffi::F32, true>), JAMJAX_BIND(ffi::F32));
