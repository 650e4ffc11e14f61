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
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <thread>
#include <vector>

#ifdef __linux__
#include <pthread.h>
#include <sched.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// ---------------------------------------------------------------------------------------------------
// Helper threads for the pair loop. A worker process whose fellow workers have run out of jobs asks for
// more threads (JamjaxSetThreads); the slots are then split into contiguous ranges computed in parallel,
// and the forces are scattered afterwards by one thread in slot order, so every sum is formed in the
// same order as on one thread and the result does not depend on the number of threads.
// Helpers spin while the kernel is in threaded mode (the cores they run on are otherwise idle) and sleep
// on a condition variable when it is back to one thread.
class Pool {
 public:
  static Pool& Get() {
    static Pool* pool = new Pool();  // never destroyed: helpers may still be asleep at process exit
    return *pool;
  }

  int Threads() const { return threads_.load(std::memory_order_relaxed); }

  // n threads in all (the caller included); helpers pinned to `cores` when not empty. Returns the old n.
  int Configure(int n, std::vector<int> cores) {
    std::lock_guard<std::mutex> lk(m_);
    const int old = threads_.load();
    n = std::max(1, std::min(n, kMaxThreads));
    cores_ = std::move(cores);
    while (static_cast<int>(helpers_.size()) < n - 1) {
      const int id = static_cast<int>(helpers_.size()) + 1;
      helpers_.emplace_back([this, id, seen = gen_.load()] { Loop(id, seen); });
    }
    for (auto& h : helpers_) Pin(h);
    threads_.store(n);
    active_.store(n > 1);
    cv_.notify_all();
    return old;
  }

  // task(c) for c in [0, n): c = 0 on the calling thread, the others on helpers; returns when all are done.
  template <typename F>
  void Run(int n, F& task) {
    std::lock_guard<std::mutex> one_at_a_time(run_m_);
    int helpers;
    {
      std::lock_guard<std::mutex> lk(m_);
      helpers = static_cast<int>(helpers_.size());
      n = std::max(1, std::min(n, helpers + 1));
      ctx_ = &task;
      call_ = [](void* ctx, int c) { (*static_cast<F*>(ctx))(c); };
      ntask_ = n;
      pending_.store(helpers);
      gen_.fetch_add(1, std::memory_order_release);
    }
    cv_.notify_all();  // helpers asleep (one thread was asked for meanwhile) still take their share
    task(0);
    while (pending_.load(std::memory_order_acquire) > 0) Pause();
  }

 private:
  static constexpr int kMaxThreads = 256;
  static void Pause() {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
  }

  void Pin(std::thread& h) {
#ifdef __linux__
    if (cores_.empty()) return;
    cpu_set_t set;
    CPU_ZERO(&set);
    for (int c : cores_)
      if (c >= 0 && c < CPU_SETSIZE) CPU_SET(c, &set);
    pthread_setaffinity_np(h.native_handle(), sizeof(set), &set);  // best effort: unpinned if refused
#else
    (void)h;
#endif
  }

  void Loop(int id, uint64_t seen) {
    for (;;) {
      while (gen_.load(std::memory_order_acquire) == seen && active_.load(std::memory_order_relaxed)) Pause();
      if (gen_.load(std::memory_order_acquire) == seen) {  // one thread again: sleep until work or more threads
        std::unique_lock<std::mutex> lk(m_);
        cv_.wait(lk, [&] { return active_.load() || gen_.load() != seen; });
        if (gen_.load() == seen) continue;
      }
      int n;
      void* ctx;
      void (*call)(void*, int);
      {
        std::lock_guard<std::mutex> lk(m_);  // the task of this generation, published under the lock
        seen = gen_.load();
        n = ntask_;
        ctx = ctx_;
        call = call_;
      }
      if (id < n) call(ctx, id);
      pending_.fetch_sub(1, std::memory_order_acq_rel);
    }
  }

  std::mutex m_, run_m_;
  std::condition_variable cv_;
  std::vector<std::thread> helpers_;
  std::vector<int> cores_;
  std::atomic<int> threads_{1};
  std::atomic<bool> active_{false};
  std::atomic<uint64_t> gen_{0};
  std::atomic<int> pending_{0};
  int ntask_ = 1;
  void* ctx_ = nullptr;
  void (*call_)(void*, int) = nullptr;
};

// fewer slots than this per thread are not worth a hand-off
constexpr int64_t kMinSlotsPerThread = 512;
constexpr int64_t kMaxRanges = 64;

// One batch member's arrays and contact coefficients.
template <typename T>
struct Lane {
  int64_t N;
  const T *__restrict__ s, *__restrict__ v, *__restrict__ w, *__restrict__ L, *__restrict__ r, *__restrict__ m,
      *__restrict__ o, *__restrict__ h0;
  const int32_t *__restrict__ ib, *__restrict__ jb;
  const bool* __restrict__ act;
  T kn, kt, gn, gt, mu, dt, inv_kt;
  T* __restrict__ hout;
};

// Slot k's pair law: false when the slot is padding or the spheres do not touch (its spring is then
// zeroed). Otherwise the force on i (f), the tangential torque vector before the radii (t: the torques
// on i and j are -r_i t and -r_j t), and the virial terms f * branch (p); the new spring goes to hout.
template <typename T, bool kFriction>
__attribute__((always_inline)) inline bool Slot(const Lane<T>& z, int64_t k, T f[3], T t[3], T p[3]) {
  const int64_t N = z.N;
  const int64_t i = z.ib[k], j = z.jb[k];
  T* hk = kFriction ? z.hout + 3 * k : nullptr;
  if (kFriction) hk[0] = hk[1] = hk[2] = T(0);  // a pair that does not touch forgets its spring
  if (i >= N || j >= N || i < 0 || j < 0) return false;  // padding slot
  // minimum image in fractional coordinates (jax-md periodic_general: mod(d + 1/2, 1) - 1/2)
  T d[3];
  for (int a = 0; a < 3; ++a) {
    T x = z.s[3 * i + a] - z.s[3 * j + a] + T(0.5);
    x = x - std::floor(x) - T(0.5);
    d[a] = x * z.L[a];
  }
  if (!(z.act[i] && z.act[j])) return false;
  const T ri = z.r[i], rj = z.r[j], rsum = ri + rj;
  const T r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
  if (!(r2 < rsum * rsum)) return false;  // not touching: no square root needed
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
  if (!(delta > T(0))) return false;
  const T reff = ri * rj / rsum;
  const T poly = std::sqrt(delta * reff);
  const T mi = z.m[i], mj = z.m[j];
  const T meff = mi * mj / (mi + mj);
  const T* vb = z.v;
  const T vr[3] = {vb[3 * i] - vb[3 * j], vb[3 * i + 1] - vb[3 * j + 1], vb[3 * i + 2] - vb[3 * j + 2]};
  const T vn = vr[0] * n[0] + vr[1] * n[1] + vr[2] * n[2];
  const T fn = poly * (z.kn * delta - meff * z.gn * vn);
  for (int a = 0; a < 3; ++a) f[a] = fn * n[a];
  if (kFriction) {
    const T* wb = z.w;
    const T ws[3] = {ri * wb[3 * i] + rj * wb[3 * j], ri * wb[3 * i + 1] + rj * wb[3 * j + 1],
                     ri * wb[3 * i + 2] + rj * wb[3 * j + 2]};
    const T wxn[3] = {ws[1] * n[2] - ws[2] * n[1], ws[2] * n[0] - ws[0] * n[2], ws[0] * n[1] - ws[1] * n[0]};
    T vt[3], sh[3], damp[3], fs[3];
    const T* h0 = z.h0 + 3 * k;
    for (int a = 0; a < 3; ++a) {
      vt[a] = vr[a] - vn * n[a] - wxn[a];
      sh[a] = h0[a] + vt[a] * z.dt;
    }
    const T shn = sh[0] * n[0] + sh[1] * n[1] + sh[2] * n[2];
    for (int a = 0; a < 3; ++a) {
      sh[a] = sh[a] - shn * n[a];
      damp[a] = meff * z.gt * vt[a];
      fs[a] = -poly * (z.kt * sh[a] + damp[a]);
    }
    const T fs2 = fs[0] * fs[0] + fs[1] * fs[1] + fs[2] * fs[2];
    const T cap = z.mu * std::fabs(fn);
    if (fs2 > cap * cap) {  // Coulomb cap: scale the force, reset the spring to match it
      const T scale = cap / std::sqrt(fs2);
      for (int a = 0; a < 3; ++a) {
        sh[a] = scale * (sh[a] + damp[a] * z.inv_kt) - damp[a] * z.inv_kt;
        fs[a] = fs[a] * scale;
      }
    }
    t[0] = n[1] * fs[2] - n[2] * fs[1];
    t[1] = n[2] * fs[0] - n[0] * fs[2];
    t[2] = n[0] * fs[1] - n[1] * fs[0];
    for (int a = 0; a < 3; ++a) {
      f[a] += fs[a];
      hk[a] = sh[a];
    }
  }
  for (int a = 0; a < 3; ++a) {
    // contact virial per axis: force on i times the branch vector (centre-to-centre of the bodies)
    const T branch = z.o ? d[a] - (z.o[3 * i + a] - z.o[3 * j + a]) : d[a];
    p[a] = f[a] * branch;
  }
  return true;
}

// Slot k's contribution added to the forces, torques and virial (the only writes shared between slots).
template <typename T, bool kFriction>
__attribute__((always_inline)) inline void Scatter(const Lane<T>& z, int64_t k, const T f[3], const T t[3], const T p[3], T* fb, T* tb,
                    double vir[3]) {
  const int64_t i = z.ib[k], j = z.jb[k];
  if (kFriction) {
    const T ri = z.r[i], rj = z.r[j];
    for (int a = 0; a < 3; ++a) {
      tb[3 * i + a] -= ri * t[a];
      tb[3 * j + a] -= rj * t[a];
    }
  }
  for (int a = 0; a < 3; ++a) {
    fb[3 * i + a] += f[a];
    fb[3 * j + a] -= f[a];
    vir[a] += p[a];
  }
}

// Kept out of line: inlined into Impl, GCC drops the __restrict__ of these parameters and reloads the
// inputs after every store into force, torque and hist_out.
template <typename T, bool kFriction>
__attribute__((noinline)) void Pairs(int64_t B, int64_t N, int64_t M, const T* __restrict__ s, const T* __restrict__ v,
           const T* __restrict__ w, const T* __restrict__ box, const int32_t* __restrict__ idx,
           const T* __restrict__ hist, const T* __restrict__ radius, const T* __restrict__ mass,
           const bool* __restrict__ active, const T* __restrict__ offset, const T* __restrict__ law,
           T* __restrict__ force, T* __restrict__ torque, T* __restrict__ hist_out, T* __restrict__ virial,
           int32_t* __restrict__ contacts) {
  const int threads = static_cast<int>(std::min<int64_t>({Pool::Get().Threads(), M / kMinSlotsPerThread, kMaxRanges}));
  thread_local std::vector<T> scratch;  // threaded path: f, t, p of each touching slot
  thread_local std::vector<int64_t> touching;  // and the slot
  for (int64_t b = 0; b < B; ++b) {
    const T* lb = law + b * 6;
    Lane<T> z;
    z.N = N;
    z.kn = lb[0], z.kt = lb[1], z.gn = lb[2], z.gt = lb[3], z.mu = lb[4], z.dt = lb[5];
    z.inv_kt = T(1) / z.kt;
    z.s = s + b * N * 3;
    z.v = v + b * N * 3;
    z.w = kFriction ? w + b * N * 3 : nullptr;
    z.L = box + b * 3;
    z.ib = idx + b * 2 * M;
    z.jb = z.ib + M;
    z.r = radius + b * N;
    z.m = mass + b * N;
    z.act = active + b * N;
    z.o = offset ? offset + b * N * 3 : nullptr;
    z.h0 = kFriction ? hist + b * M * 3 : nullptr;
    z.hout = kFriction ? hist_out + b * M * 3 : nullptr;
    T* fb = force + b * N * 3;
    T* tb = kFriction ? torque + b * N * 3 : nullptr;
    double vir[3] = {0.0, 0.0, 0.0};
    int32_t count = 0;
    std::memset(fb, 0, sizeof(T) * N * 3);
    if (kFriction) std::memset(tb, 0, sizeof(T) * N * 3);
    if (threads <= 1) {
      for (int64_t k = 0; k < M; ++k) {
        T f[3], t[3], p[3];
        if (!Slot<T, kFriction>(z, k, f, t, p)) continue;
        ++count;
        Scatter<T, kFriction>(z, k, f, t, p, fb, tb, vir);
      }
    } else {
      // each range writes its touching slots, in order, into its own part of the scratch arrays
      scratch.resize(static_cast<size_t>(M) * 9);
      touching.resize(static_cast<size_t>(M));
      T* sc = scratch.data();
      int64_t* kk = touching.data();
      int64_t found[kMaxRanges];
      auto range = [&](int c) {
        const int64_t lo = M * c / threads, hi = M * (c + 1) / threads;
        int64_t q = lo;
        for (int64_t k = lo; k < hi; ++k) {
          if (Slot<T, kFriction>(z, k, sc + 9 * q, sc + 9 * q + 3, sc + 9 * q + 6)) kk[q++] = k;
        }
        found[c] = q;
      };
      Pool::Get().Run(threads, range);
      for (int c = 0; c < threads; ++c) {
        for (int64_t q = M * c / threads; q < found[c]; ++q) {
          ++count;
          Scatter<T, kFriction>(z, kk[q], sc + 9 * q, sc + 9 * q + 3, sc + 9 * q + 6, fb, tb, vir);
        }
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

// Threads of the pair loop in this process (1: the caller alone), helpers pinned to `cores` (ncores of
// them; none: not pinned). Returns the previous count. Called by jamjax.engine.native.set_threads.
extern "C" __attribute__((visibility("default"))) int JamjaxSetThreads(int n, const int* cores, int ncores) {
  std::vector<int> list(cores, cores + (cores ? ncores : 0));
  return Pool::Get().Configure(n, std::move(list));
}
