#include "voting.h"

#include <algorithm>
#include <cmath>
#include <thread>
#include <vector>

namespace mvpnp {
namespace voting {
namespace {

// Hypotheses tested together per pass over the pixels: each pixel's six plane values are loaded once
// for kBlock points, which keeps the loop bound by arithmetic, not by loads.
constexpr int kBlock = 8;

// Runs fn(q) for q in [0, Q) on up to n_threads threads (contiguous chunks; costs are equal).
template <class Fn>
void ForProblems(int Q, int n_threads, Fn fn) {
  const int T = std::max(1, std::min(n_threads, Q));
  auto part = [&](int t) {
    for (int q = Q * t / T; q < Q * (t + 1) / T; ++q) fn(q);
  };
  std::vector<std::thread> pool;
  pool.reserve(T - 1);
  for (int t = 1; t < T; ++t) pool.emplace_back(part, t);
  part(0);
  for (auto& th : pool) th.join();
}

// The counting loop may contract into FMAs (it is the one stage that need not round like PyTorch's:
// a matrix product's sums round their own way too).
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

inline bool Inlier(const float* nx, const float* ny, const float* off, int P, int p, float hx, float hy) {
  return nx[p] * hx + ny[p] * hy + off[p] < 0.0f && nx[P + p] * hx + ny[P + p] * hy + off[P + p] < 0.0f;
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

void GatherVotes(const int64_t* idx, const int64_t* count, int B, int P, const float* field, const int64_t* st,
                 int K, int W, float* uv, float* centre, float* direction, uint8_t* usable) {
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
    for (int k = 0; k < K; ++k) {
      const size_t q = static_cast<size_t>(b) * K + k;
      float* dx = direction + q * 2 * P;
      float* dy = dx + P;
      uint8_t* ok = usable + q * P;
      const float* f = field + b * st[0] + k * st[1];
      for (int p = 0; p < P; ++p) {
        const int64_t row = ib[p] / W, col = ib[p] % W;
        const float x = f[row * st[3] + col * st[4]], y = f[st[2] + row * st[3] + col * st[4]];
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
  ForProblems(Q, n_threads, [&](int q) {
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

void RefineKeypoints(const float* uv, const float* direction, const float* planes, int B, int K, int P,
                     int iterations, double* x, int n_threads) {
  ForProblems(B * K, n_threads, [&](int q) {
    const int b = q / K;
    const float* pu = uv + static_cast<size_t>(b) * 2 * P;
    const float* pv = pu + P;
    const float* vx = direction + static_cast<size_t>(q) * 2 * P;
    const float* vy = vx + P;
    const float* nx = planes + static_cast<size_t>(q) * 6 * P;
    const float* ny = nx + 2 * P;
    const float* off = ny + 2 * P;
    double x0 = x[2 * q], x1 = x[2 * q + 1];
    for (int it = 0; it <= iterations; ++it) {
      const float hx = static_cast<float>(x0), hy = static_cast<float>(x1);
      double a = 0, c = 0, bb = 0, g0 = 0, g1 = 0;
      for (int p = 0; p < P; ++p) {
        if (!Inlier(nx, ny, off, P, p, hx, hy)) continue;
        const double m0 = -static_cast<double>(vy[p]), m1 = vx[p];  // the vote's line normal
        const double r0 = x0 - pu[p], r1 = x1 - pv[p];
        const double dist2 = std::max(r0 * r0 + r1 * r1, 1.0);
        if (it == 0) {  // nearest point to the lines: n n^T x = n (n . p), weighted by 1 / dist^2
          const double w = 1.0 / dist2, np = m0 * pu[p] + m1 * pv[p];
          a += w * m0 * m0;
          c += w * m1 * m1;
          bb += w * m0 * m1;
          g0 += w * m0 * np;
          g1 += w * m1 * np;
        } else {  // Gauss-Newton on res = sin(angle) = n . r / |r|
          const double dist = std::sqrt(dist2), s = m0 * r0 + m1 * r1, res = s / dist;
          const double k = s / (dist2 * dist);
          const double j0 = m0 / dist - k * r0, j1 = m1 / dist - k * r1;
          a += j0 * j0;
          c += j1 * j1;
          bb += j0 * j1;
          g0 += j0 * res;
          g1 += j1 * res;
        }
      }
      double s0, s1;
      if (!Solve2(a, c, bb, g0, g1, &s0, &s1)) continue;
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

}  // namespace voting
}  // namespace mvpnp
