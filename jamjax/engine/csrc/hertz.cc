// Native pair kernel for jamjax: eqns (1)-(2) over a jax-md OrderedSparse neighbour list, as an XLA FFI
// custom call (CPU). It computes exactly what jamjax.engine.pairs.contact_forces computes (the
// reference, pure jax.numpy) in blocks of pair slots, where XLA:CPU needs several non-vectorised
// fusions and scatters. See jamjax/engine/native.py for the build, the Python binding and the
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
// Blocks: each range of slots is screened 128 at a time for overlapping spheres; the candidates' data are
// gathered into contiguous arrays, the law runs over them as one branch-free loop (vectorised where the
// build's target has wide vectors: `-march=native`), and the forces are summed in slot order. The
// arithmetic and the order of the sums are those of computing the slots one at a time.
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

// A block of touching candidates, gathered into contiguous arrays (structure of arrays) so that the law's
// arithmetic runs as one branch-free loop the compiler vectorises; the force sums stay a scalar loop in
// slot order, so the result is bit for bit that of computing the slots one at a time.
constexpr int kBlock = 128;

template <typename T>
struct Block {
  alignas(64) T dx[kBlock], dy[kBlock], dz[kBlock], r2[kBlock];
  alignas(64) T ri[kBlock], rj[kBlock], mi[kBlock], mj[kBlock];
  alignas(64) T vx[kBlock], vy[kBlock], vz[kBlock];     // relative velocity v_i - v_j
  alignas(64) T wx[kBlock], wy[kBlock], wz[kBlock];     // r_i w_i + r_j w_j
  alignas(64) T hx[kBlock], hy[kBlock], hz[kBlock];     // spring in, then spring out
  alignas(64) T fx[kBlock], fy[kBlock], fz[kBlock];     // force on i
  alignas(64) T tx[kBlock], ty[kBlock], tz[kBlock];     // n x f_t
  alignas(64) int32_t slot[kBlock];
  alignas(64) T ok[kBlock];                             // overlap > 0: 1, else 0
};

// The law on the block's n contacts: eqns (1)-(2), the same operations in the same order as the pure-JAX
// law (jamjax.engine.pairs), with selects where that law selects. Vector sqrt and division are IEEE
// correctly rounded like the scalar ones, so the vector width does not change a bit of the result.
template <typename T, bool kFriction>
__attribute__((noinline)) void BlockLaw(int n, const T* __restrict__ lb, Block<T>* __restrict__ b) {
  const T kn = lb[0], kt = lb[1], gn = lb[2], gt = lb[3], mu = lb[4], dt = lb[5];
  const T inv_kt = T(1) / kt;
  for (int q = 0; q < n; ++q) {
    const T r2 = b->r2[q];
    const bool pos = r2 > T(0);
    const T dist = pos ? std::sqrt(r2) : T(0);  // coincident centres: a fixed normal keeps the force finite
    const T inv = T(1) / (pos ? dist : T(1));
    const T nx = pos ? b->dx[q] * inv : T(1), ny = pos ? b->dy[q] * inv : T(0), nz = pos ? b->dz[q] * inv : T(0);
    const T ri = b->ri[q], rj = b->rj[q], rsum = ri + rj;
    const T delta = rsum - dist;
    b->ok[q] = delta > T(0) ? T(1) : T(0);
    const T reff = ri * rj / rsum;
    const T poly = std::sqrt(delta > T(0) ? delta * reff : T(0));
    const T mi = b->mi[q], mj = b->mj[q];
    const T meff = mi * mj / (mi + mj);
    const T vrx = b->vx[q], vry = b->vy[q], vrz = b->vz[q];
    const T vn = vrx * nx + vry * ny + vrz * nz;
    const T fn = poly * (kn * delta - meff * gn * vn);
    T fx = fn * nx, fy = fn * ny, fz = fn * nz;
    if (kFriction) {
      const T wsx = b->wx[q], wsy = b->wy[q], wsz = b->wz[q];
      const T wxnx = wsy * nz - wsz * ny, wxny = wsz * nx - wsx * nz, wxnz = wsx * ny - wsy * nx;
      const T vtx = vrx - vn * nx - wxnx, vty = vry - vn * ny - wxny, vtz = vrz - vn * nz - wxnz;
      T shx = b->hx[q] + vtx * dt, shy = b->hy[q] + vty * dt, shz = b->hz[q] + vtz * dt;
      const T shn = shx * nx + shy * ny + shz * nz;
      shx = shx - shn * nx;
      shy = shy - shn * ny;
      shz = shz - shn * nz;
      const T dmx = meff * gt * vtx, dmy = meff * gt * vty, dmz = meff * gt * vtz;
      T fsx = -poly * (kt * shx + dmx), fsy = -poly * (kt * shy + dmy), fsz = -poly * (kt * shz + dmz);
      const T fs2 = fsx * fsx + fsy * fsy + fsz * fsz;
      const T cap = mu * std::fabs(fn);
      const bool slide = fs2 > cap * cap;  // Coulomb cap: scale the force, reset the spring to match it
      const T scale = cap / std::sqrt(slide ? fs2 : T(1));
      shx = slide ? scale * (shx + dmx * inv_kt) - dmx * inv_kt : shx;
      shy = slide ? scale * (shy + dmy * inv_kt) - dmy * inv_kt : shy;
      shz = slide ? scale * (shz + dmz * inv_kt) - dmz * inv_kt : shz;
      fsx = slide ? fsx * scale : fsx;
      fsy = slide ? fsy * scale : fsy;
      fsz = slide ? fsz * scale : fsz;
      b->tx[q] = ny * fsz - nz * fsy;
      b->ty[q] = nz * fsx - nx * fsz;
      b->tz[q] = nx * fsy - ny * fsx;
      b->hx[q] = shx;
      b->hy[q] = shy;
      b->hz[q] = shz;
      fx += fsx;
      fy += fsy;
      fz += fsz;
    }
    b->fx[q] = fx;
    b->fy[q] = fy;
    b->fz[q] = fz;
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
  thread_local Block<T> blk;
  Block<T>* __restrict__ b = &blk;
  double v0 = 0.0, v1 = 0.0, v2 = 0.0;
  int32_t count = 0;
  for (int64_t kb0 = k0; kb0 < k1; kb0 += kBlock) {
    const int64_t kend = k1 < kb0 + kBlock ? k1 : kb0 + kBlock;
    // screen: the slots whose spheres overlap, listed without a branch per slot
    int n = 0;
    for (int64_t k = kb0; k < kend; ++k) {
      const int64_t i0 = ib[k], j0 = jb[k];
      if (i0 >= N || j0 >= N || i0 < 0 || j0 < 0) continue;  // padding slot (they come in runs: predictable)
      const int64_t i = i0, j = j0;
      T d[3];
      for (int a = 0; a < 3; ++a) {  // minimum image (jax-md periodic_general: mod(d + 1/2, 1) - 1/2)
        T x = sb[3 * i + a] - sb[3 * j + a] + T(0.5);
        x = x - std::floor(x) - T(0.5);
        d[a] = x * Lb[a];
      }
      const T rsum = rb[i] + rb[j];
      const T r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
      b->dx[n] = d[0];
      b->dy[n] = d[1];
      b->dz[n] = d[2];
      b->r2[n] = r2;
      b->slot[n] = static_cast<int32_t>(k);
      n += ab[i] & ab[j] & (r2 < rsum * rsum);
    }
    // gather what the law needs of each candidate's two spheres
    for (int q = 0; q < n; ++q) {
      const int64_t k = b->slot[q], i = ib[k], j = jb[k];
      const T ri = rb[i], rj = rb[j];
      b->ri[q] = ri;
      b->rj[q] = rj;
      b->mi[q] = mb[i];
      b->mj[q] = mb[j];
      b->vx[q] = vb[3 * i] - vb[3 * j];
      b->vy[q] = vb[3 * i + 1] - vb[3 * j + 1];
      b->vz[q] = vb[3 * i + 2] - vb[3 * j + 2];
      if (kFriction) {
        b->wx[q] = ri * wb[3 * i] + rj * wb[3 * j];
        b->wy[q] = ri * wb[3 * i + 1] + rj * wb[3 * j + 1];
        b->wz[q] = ri * wb[3 * i + 2] + rj * wb[3 * j + 2];
        b->hx[q] = h0b[3 * k];
        b->hy[q] = h0b[3 * k + 1];
        b->hz[q] = h0b[3 * k + 2];
      }
    }
    BlockLaw<T, kFriction>(n, lb, b);
    // sum in slot order
    for (int q = 0; q < n; ++q) {
      if (!(b->ok[q] > T(0))) continue;
      ++count;
      const int64_t k = b->slot[q], i = ib[k], j = jb[k];
      const T f[3] = {b->fx[q], b->fy[q], b->fz[q]};
      if (kFriction) {
        const T ri = b->ri[q], rj = b->rj[q];
        const T t[3] = {b->tx[q], b->ty[q], b->tz[q]};
        hb[3 * k] = b->hx[q];
        hb[3 * k + 1] = b->hy[q];
        hb[3 * k + 2] = b->hz[q];
        for (int a = 0; a < 3; ++a) {
          tb[3 * i + a] -= ri * t[a];
          tb[3 * j + a] -= rj * t[a];
        }
      }
      // contact virial per axis: force on i times the branch vector (centre-to-centre of the bodies)
      T branch[3] = {b->dx[q], b->dy[q], b->dz[q]};
      if (ob) {
        for (int a = 0; a < 3; ++a) branch[a] = branch[a] - (ob[3 * i + a] - ob[3 * j + a]);
      }
      for (int a = 0; a < 3; ++a) {
        fb[3 * i + a] += f[a];
        fb[3 * j + a] -= f[a];
      }
      v0 += f[0] * branch[0];
      v1 += f[1] * branch[1];
      v2 += f[2] * branch[2];
    }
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
