#include "voting/voting.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <thread>
#include <utility>
#include <vector>

namespace mvpnp {
namespace voting {
namespace {

// Hypotheses tested together per pass over the pixels: each pixel's six plane values are loaded once
// for kBlock points, which keeps the loop bound by arithmetic, not by loads.
constexpr int kBlock = 8;

// Work (pixel-point tests) a thread must have before another one is started: starting a thread costs
// tens of microseconds, as much as ~1 M tests.
constexpr double kTestsPerThread = 8.0e6;

// Runs fn(q) for q in [0, Q) on up to n_threads threads (contiguous chunks; costs are equal), fewer
// when the work (`tests` in all) is small.
template <class Fn>
void ForProblems(int Q, int n_threads, double tests, Fn fn) {
  const int by_work = static_cast<int>(std::max(1.0, tests / kTestsPerThread));
  const int T = std::max(1, std::min({n_threads, Q, by_work}));
  auto part = [&](int t) {
    for (int q = Q * t / T; q < Q * (t + 1) / T; ++q) fn(q);
  };
  std::vector<std::thread> pool;
  pool.reserve(T - 1);
  for (int t = 1; t < T; ++t) pool.emplace_back(part, t);
  part(0);
  for (auto& th : pool) th.join();
}

// The counting and refinement loops may contract into FMAs: neither needs to round like PyTorch's
// elementwise operations (a matrix product's sums round their own way, and the refinement sums in
// float64 where PyTorch's sums in float32).
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
#define MVPNP_CLONES __attribute__((target_clones("avx512f", "avx2", "default"), optimize("fp-contract=fast")))
#else
#define MVPNP_CLONES
#endif

// Counts of kBlock points (hx, hy) against P pixels.
MVPNP_CLONES
void CountBlock(const float* __restrict nx, const float* __restrict ny, const float* __restrict off, int P,
                const float* hx, const float* hy, int32_t* out) {
  int32_t c[kBlock] = {0};
  float x[kBlock], y[kBlock];
  for (int j = 0; j < kBlock; ++j) {
    x[j] = hx[j];
    y[j] = hy[j];
  }
  for (int p = 0; p < P; ++p) {
    const float ax = nx[p], ay = ny[p], ao = off[p];
    const float bx = nx[P + p], by = ny[P + p], bo = off[P + p];
    for (int j = 0; j < kBlock; ++j) {
      const float b1 = ax * x[j] + ay * y[j] + ao;
      const float b2 = bx * x[j] + by * y[j] + bo;
      c[j] += static_cast<int32_t>(std::max(b1, b2) < 0.0f);  // both < 0
    }
  }
  for (int j = 0; j < kBlock; ++j) out[j] = c[j];
}

// x = A^-1 g for the symmetric A = [[a, b], [b, c]]; false when A is (near) singular.
inline bool Solve2(double a, double c, double b, double g0, double g1, double* x0, double* x1) {
  const double det = a * c - b * b, tr = a + c;
  if (!(tr > 0.0 && det > 1e-9 * tr * tr)) return false;
  *x0 = (c * g0 - b * g1) / det;
  *x1 = (a * g1 - b * g0) / det;
  return true;
}

}  // namespace

void CountObjectPixels(const uint8_t* mask, int B, int64_t HW, int64_t* count) {
  for (int b = 0; b < B; ++b) {
    const uint8_t* m = mask + static_cast<size_t>(b) * HW;
    int64_t n = 0, p = 0;
    for (; p + 8 <= HW; p += 8) {
      uint64_t word;
      std::memcpy(&word, m + p, 8);
      if (word == 0) continue;
      for (int i = 0; i < 8; ++i) n += m[p + i] != 0;
    }
    for (; p < HW; ++p) n += m[p] != 0;
    count[b] = n;
  }
}

bool SelectPixels(const uint8_t* mask, const float* keys, int64_t n_keys, int B, int64_t HW, int P, int64_t* idx,
                  int64_t* count) {
  std::vector<int64_t> obj;
  std::vector<std::pair<float, int64_t>> cand;
  int64_t k = 0;
  for (int b = 0; b < B; ++b) {
    const uint8_t* m = mask + static_cast<size_t>(b) * HW;
    obj.clear();
    int64_t p = 0;
    for (; p + 8 <= HW; p += 8) {  // masks are mostly background: skip 8 empty bytes at a time
      uint64_t word;
      std::memcpy(&word, m + p, 8);
      if (word == 0) continue;
      for (int i = 0; i < 8; ++i)
        if (m[p + i]) obj.push_back(p + i);
    }
    for (; p < HW; ++p)
      if (m[p]) obj.push_back(p);
    const int64_t n_obj = static_cast<int64_t>(obj.size());
    if (k + n_obj > n_keys) return false;
    const float* kb = keys + k;
    k += n_obj;
    const int64_t n = std::min<int64_t>(n_obj, P);
    // The keys are uniform in [0, 1): the n smallest lie below a bound a little above n / n_obj (most
    // often), so only those pixels are ordered; if too few are, every pixel is.
    const double bound = n_obj > n ? (1.25 + 4.0 / std::sqrt(static_cast<double>(n) + 1.0)) * n / n_obj : 2.0;
    cand.clear();
    for (int64_t j = 0; j < n_obj; ++j)
      if (kb[j] < bound) cand.emplace_back(kb[j], obj[j]);
    if (static_cast<int64_t>(cand.size()) < n) {
      cand.clear();
      for (int64_t j = 0; j < n_obj; ++j) cand.emplace_back(kb[j], obj[j]);
    }
    // (key, pixel) pairs are distinct, so "the n smallest" is one set: the PyTorch stage's stable sort by key
    if (n < static_cast<int64_t>(cand.size())) std::nth_element(cand.begin(), cand.begin() + n, cand.end());
    int64_t* out = idx + static_cast<size_t>(b) * P;
    for (int64_t i = 0; i < n; ++i) out[i] = cand[i].second;
    std::sort(out, out + n);  // raster order
    std::fill(out + n, out + P, int64_t{0});
    count[b] = n;
  }
  return k == n_keys;
}

void GatherVotes(const int64_t* idx, const int64_t* count, int B, int P, const float* field, const int64_t* st,
                 int K, int W, float* uv, float* centre, float* direction, uint8_t* usable) {
  std::vector<int64_t> offsets;
  for (int b = 0; b < B; ++b) {
    const int64_t* ib = idx + static_cast<size_t>(b) * P;
    const int n = static_cast<int>(std::min<int64_t>(count[b], P));
    float* u = uv + static_cast<size_t>(b) * 2 * P;
    float* v = u + P;
    // integer coordinates: the float32 sums are exact, as in the PyTorch stage
    double su = 0.0, sv = 0.0;
    for (int p = 0; p < P; ++p) {
      u[p] = static_cast<float>(ib[p] % W);
      v[p] = static_cast<float>(ib[p] / W);
      if (p < n) {
        su += u[p];
        sv += v[p];
      }
    }
    const float cnt = static_cast<float>(std::max(n, 1));
    const float cu = static_cast<float>(su) / cnt, cv = static_cast<float>(sv) / cnt;
    centre[2 * b] = cu;
    centre[2 * b + 1] = cv;
    for (int p = 0; p < P; ++p) {
      u[p] -= cu;
      v[p] -= cv;
    }
    offsets.resize(P);  // each kept pixel's element offset in an (H, W) plane of the field
    for (int p = 0; p < P; ++p) offsets[p] = (ib[p] / W) * st[3] + (ib[p] % W) * st[4];
    for (int k = 0; k < K; ++k) {
      const size_t q = static_cast<size_t>(b) * K + k;
      float* dx = direction + q * 2 * P;
      float* dy = dx + P;
      uint8_t* ok = usable + q * P;
      const float* f = field + b * st[0] + k * st[1];
      for (int p = 0; p < P; ++p) {
        const float x = f[offsets[p]], y = f[st[2] + offsets[p]];
        const float xx = x * x, yy = y * y;
        const float norm = std::sqrt(xx + yy);
        const bool use = std::isfinite(norm) && norm > 1e-6f && p < n;
        const float d = std::max(norm, 1e-6f);
        ok[p] = use;
        dx[p] = use ? x / d : 0.0f;
        dy[p] = use ? y / d : 0.0f;
      }
    }
  }
}

void ConePlanes(const float* uv, const float* direction, const uint8_t* usable, int B, int K, int P, float t,
                float* planes) {
  for (int b = 0; b < B; ++b) {
    const float* u = uv + static_cast<size_t>(b) * 2 * P;
    const float* v = u + P;
    for (int k = 0; k < K; ++k) {
      const size_t q = static_cast<size_t>(b) * K + k;
      const float* vx = direction + q * 2 * P;
      const float* vy = vx + P;
      const uint8_t* ok = usable + q * P;
      float* nx = planes + q * 6 * P;
      float* ny = nx + 2 * P;
      float* off = ny + 2 * P;
      for (int p = 0; p < P; ++p) {
        const float tx = t * vx[p], ty = t * vy[p];
        const float wx = -vy[p], wy = vx[p];  // the vote turned by +90 degrees
        nx[p] = wx - tx;
        ny[p] = wy - ty;
        nx[P + p] = -wx - tx;
        ny[P + p] = -wy - ty;
        const float a1 = nx[p] * u[p], b1 = ny[p] * v[p];
        const float a2 = nx[P + p] * u[p], b2 = ny[P + p] * v[p];
        off[p] = ok[p] ? -(a1 + b1) : 1.0f;
        off[P + p] = -(a2 + b2);
      }
    }
  }
}

void DrawHypotheses(const float* uv, const float* direction, const uint8_t* usable, const int64_t* count, int B,
                    int K, int P, const float* r, int N, float parallel_sin, float far_px, float* points,
                    uint8_t* ok) {
  for (int b = 0; b < B; ++b) {
    const float* u = uv + static_cast<size_t>(b) * 2 * P;
    const float* v = u + P;
    const float c = static_cast<float>(std::max<int64_t>(count[b], 1));
    const int64_t cmax = static_cast<int64_t>(c - 1.0f);
    for (int k = 0; k < K; ++k) {
      const size_t q = static_cast<size_t>(b) * K + k;
      const float* dx = direction + q * 2 * P;
      const float* dy = dx + P;
      const uint8_t* use = usable + q * P;
      const float* rq = r + q * 2 * N;
      float* hx = points + q * 2 * N;
      float* hy = hx + N;
      uint8_t* okq = ok + q * N;
      for (int n = 0; n < N; ++n) {
        const float ri = rq[2 * n] * c, rj = rq[2 * n + 1] * c;
        const int64_t i = std::min(static_cast<int64_t>(ri), cmax), j = std::min(static_cast<int64_t>(rj), cmax);
        const float a = dx[i] * dy[j], bb = dy[i] * dx[j];
        const float cross = a - bb;
        const float e0 = u[j] - u[i], e1 = v[j] - v[i];
        const float f0 = e0 * dy[j], f1 = e1 * dx[j];
        const float s = (f0 - f1) / (std::abs(cross) > 0.0f ? cross : 1.0f);
        const float sx = s * dx[i], sy = s * dy[i];
        const float x = u[i] + sx, y = v[i] + sy;
        const bool good = use[i] && use[j] && i != j && std::abs(cross) > parallel_sin &&
                          std::abs(x) < far_px && std::abs(y) < far_px;  // NaN fails the test
        okq[n] = good;
        hx[n] = good ? x : 0.0f;
        hy[n] = good ? y : 0.0f;
      }
    }
  }
}

void CountInliers(const float* planes, const float* points, int Q, int P, int N, int32_t* counts, int n_threads) {
  ForProblems(Q, n_threads, static_cast<double>(Q) * N * P, [&](int q) {
    const float* nx = planes + static_cast<size_t>(q) * 6 * P;
    const float* ny = nx + 2 * P;
    const float* off = ny + 2 * P;
    const float* px = points + static_cast<size_t>(q) * 2 * N;
    const float* py = px + N;
    int32_t* out = counts + static_cast<size_t>(q) * N;
    int n = 0;
    for (; n + kBlock <= N; n += kBlock) CountBlock(nx, ny, off, P, px + n, py + n, out + n);
    if (n < N) {  // the last, partial block: pad with copies of its first point
      float hx[kBlock], hy[kBlock];
      int32_t c[kBlock];
      for (int j = 0; j < kBlock; ++j) {
        hx[j] = px[std::min(n + j, N - 1)];
        hy[j] = py[std::min(n + j, N - 1)];
      }
      CountBlock(nx, ny, off, P, hx, hy, c);
      for (int j = 0; n + j < N; ++j) out[n + j] = c[j];
    }
  });
}

namespace {

// The sums of one refinement step over the P pixels of one problem (branch-free, so it vectorises):
// it == 0: n n^T and n (n . p) weighted by 1 / dist^2; else J^T J and J^T res of res = sin(angle).
MVPNP_CLONES
void RefineSums(const float* __restrict pu, const float* __restrict pv, const float* __restrict vx,
                const float* __restrict vy, const float* __restrict nx, const float* __restrict ny,
                const float* __restrict off, int P, bool linear, double x0, double x1, double S[5]) {
  const float hx = static_cast<float>(x0), hy = static_cast<float>(x1);
  double a = 0, c = 0, bb = 0, g0 = 0, g1 = 0;
  // the reductions may be reordered (SIMD lanes): float64 sums of <= P terms, their order is immaterial
  if (linear) {  // nearest point to the lines: n n^T x = n (n . p), weighted by 1 / dist^2
#pragma omp simd reduction(+ : a, c, bb, g0, g1)
    for (int p = 0; p < P; ++p) {
      const float b1 = nx[p] * hx + ny[p] * hy + off[p];
      const float b2 = nx[P + p] * hx + ny[P + p] * hy + off[P + p];
      const double in = (b1 < 0.0f && b2 < 0.0f) ? 1.0 : 0.0;
      const double m0 = -static_cast<double>(vy[p]), m1 = vx[p];  // the vote's line normal
      const double r0 = x0 - pu[p], r1 = x1 - pv[p];
      const double w = in / std::max(r0 * r0 + r1 * r1, 1.0), np = m0 * pu[p] + m1 * pv[p];
      a += w * m0 * m0;
      c += w * m1 * m1;
      bb += w * m0 * m1;
      g0 += w * m0 * np;
      g1 += w * m1 * np;
    }
  } else {  // Gauss-Newton on res = sin(angle) = n . r / |r|
#pragma omp simd reduction(+ : a, c, bb, g0, g1)
    for (int p = 0; p < P; ++p) {
      const float b1 = nx[p] * hx + ny[p] * hy + off[p];
      const float b2 = nx[P + p] * hx + ny[P + p] * hy + off[P + p];
      const double in = (b1 < 0.0f && b2 < 0.0f) ? 1.0 : 0.0;
      const double m0 = -static_cast<double>(vy[p]), m1 = vx[p];
      const double r0 = x0 - pu[p], r1 = x1 - pv[p];
      const double inv = 1.0 / std::sqrt(std::max(r0 * r0 + r1 * r1, 1.0)), s = m0 * r0 + m1 * r1, res = s * inv;
      const double k = s * inv * inv * inv;
      const double j0 = in * (m0 * inv - k * r0), j1 = in * (m1 * inv - k * r1);
      a += j0 * j0;
      c += j1 * j1;
      bb += j0 * j1;
      g0 += j0 * res;
      g1 += j1 * res;
    }
  }
  S[0] = a;
  S[1] = c;
  S[2] = bb;
  S[3] = g0;
  S[4] = g1;
}

}  // namespace

void RefineKeypoints(const float* uv, const float* direction, const float* planes, int B, int K, int P,
                     int iterations, double* x, int n_threads) {
  // about 10 tests' worth of work per pixel and step
  ForProblems(B * K, n_threads, 10.0 * B * K * P * (iterations + 1), [&](int q) {
    const int b = q / K;
    const float* pu = uv + static_cast<size_t>(b) * 2 * P;
    const float* vx = direction + static_cast<size_t>(q) * 2 * P;
    const float* nx = planes + static_cast<size_t>(q) * 6 * P;
    double x0 = x[2 * q], x1 = x[2 * q + 1];
    for (int it = 0; it <= iterations; ++it) {
      double S[5], s0, s1;
      RefineSums(pu, pu + P, vx, vx + P, nx, nx + 2 * P, nx + 4 * P, P, it == 0, x0, x1, S);
      if (!Solve2(S[0], S[1], S[2], S[3], S[4], &s0, &s1)) continue;
      if (it == 0) {
        x0 = s0;
        x1 = s1;
      } else {
        x0 -= s0;
        x1 -= s1;
      }
    }
    x[2 * q] = x0;
    x[2 * q + 1] = x1;
  });
}

void HypothesisDistribution(const float* points, const int32_t* weights, int Q, int N, int topk, double* mean,
                            double* cov, double* weight_sum) {
  const int n = topk <= 0 ? N : std::min(topk, N);
  std::vector<int> order(N);
  for (int q = 0; q < Q; ++q) {
    const float* hx = points + static_cast<size_t>(q) * 2 * N;
    const float* hy = hx + N;
    const int32_t* w = weights + static_cast<size_t>(q) * N;
    for (int i = 0; i < N; ++i) order[i] = i;
    if (n < N)  // the n largest weights, ties to the lower index: one set, as a stable sort's first n
      std::nth_element(order.begin(), order.begin() + n, order.end(),
                       [&](int a, int b) { return w[a] > w[b] || (w[a] == w[b] && a < b); });
    double ws = 0, m0 = 0, m1 = 0;
    for (int i = 0; i < n; ++i) {
      const double wi = w[order[i]];
      ws += wi;
      m0 += wi * hx[order[i]];
      m1 += wi * hy[order[i]];
    }
    const double scale = 1.0 / std::max(ws, 1e-12);
    m0 *= scale;
    m1 *= scale;
    double c00 = 0, c01 = 0, c11 = 0;
    for (int i = 0; i < n; ++i) {
      const double wi = w[order[i]], d0 = hx[order[i]] - m0, d1 = hy[order[i]] - m1;
      c00 += wi * d0 * d0;
      c01 += wi * d0 * d1;
      c11 += wi * d1 * d1;
    }
    mean[2 * q] = m0;
    mean[2 * q + 1] = m1;
    cov[4 * q] = c00 * scale;
    cov[4 * q + 1] = cov[4 * q + 2] = c01 * scale;
    cov[4 * q + 3] = c11 * scale;
    weight_sum[q] = ws;
  }
}

}  // namespace voting
}  // namespace mvpnp
