#include "minimal/p3p.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <complex>
#include <limits>

#include "minimal/minimal.h"

namespace mvpnp {
namespace detail {

using Eigen::Matrix3d;
using Eigen::Vector2d;
using Eigen::Vector3d;

namespace {
constexpr double kInf = std::numeric_limits<double>::infinity();
}  // namespace

// Closed form: an eigen-solver of the companion matrix costs about 1 us per quartic, more than the
// rest of the initialisation.
int QuarticRoots(const double a[5], double roots[4]) {
  if (!(std::abs(a[0]) > 1e-14 * (std::abs(a[1]) + std::abs(a[2]) + std::abs(a[3]) + std::abs(a[4])))) return 0;
  using C = std::complex<double>;
  const double B = a[1] / a[0], Cc = a[2] / a[0], D = a[3] / a[0], E = a[4] / a[0];
  // Depressed quartic y^4 + p y^2 + q y + r, x = y - B / 4.
  const double B2 = B * B;
  const double p = Cc - 3.0 * B2 / 8.0;
  const double q = D - B * Cc / 2.0 + B2 * B / 8.0;
  const double r = E - B * D / 4.0 + B2 * Cc / 16.0 - 3.0 * B2 * B2 / 256.0;
  C y[4];
  const double scale = 1.0 + std::abs(p) + std::sqrt(std::abs(r));
  if (std::abs(q) <= 1e-14 * scale * std::sqrt(scale)) {
    // Biquadratic: y^2 = (-p +- sqrt(p^2 - 4 r)) / 2.
    const C d = std::sqrt(C(p * p - 4.0 * r));
    const C z1 = (-p + d) / 2.0, z2 = (-p - d) / 2.0;
    y[0] = std::sqrt(z1);
    y[1] = -y[0];
    y[2] = std::sqrt(z2);
    y[3] = -y[2];
  } else {
    // Resolvent cubic m^3 + p m^2 + (p^2 / 4 - r) m - q^2 / 8 = 0: negative at 0 and increasing to
    // +inf, so its largest root m is real and > 0 (all in real arithmetic from here on).
    const double ca = p, cb = p * p / 4.0 - r, cc = -q * q / 8.0;
    const double P = cb - ca * ca / 3.0, Q = 2.0 * ca * ca * ca / 27.0 - ca * cb / 3.0 + cc;
    const double disc = Q * Q / 4.0 + P * P * P / 27.0;
    double m;
    if (disc > 0.0) {
      const double sd = std::sqrt(disc);
      m = std::cbrt(-Q / 2.0 + sd) + std::cbrt(-Q / 2.0 - sd) - ca / 3.0;
    } else {  // three real roots (P < 0): the largest, trigonometric form
      const double rho = std::sqrt(-P / 3.0);
      const double c = std::max(-1.0, std::min(1.0, -Q / (2.0 * rho * rho * rho)));
      m = 2.0 * rho * std::cos(std::acos(c) / 3.0) - ca / 3.0;
    }
    for (int it = 0; it < 2; ++it) {  // Newton polish of the cubic root
      const double f = ((m + ca) * m + cb) * m + cc, df = (3.0 * m + 2.0 * ca) * m + cb;
      if (!(df != 0.0)) break;
      const double mn = m - f / df;
      if (!std::isfinite(mn)) break;
      m = mn;
    }
    if (!(m > 0.0) || !std::isfinite(m)) return 0;
    // y^2 -+ s y + (p / 2 + m +- q / (2 s)) = 0, s = sqrt(2 m).
    const double s = std::sqrt(2.0 * m), h = p / 2.0 + m, g = q / (2.0 * s);
    const auto quadratic = [](double b, double c, C* y1, C* y2) {  // y^2 + b y + c = 0
      const double d = b * b - 4.0 * c;
      if (d >= 0.0) {
        const double sq = std::sqrt(d);
        *y1 = C((-b + sq) / 2.0, 0.0);
        *y2 = C((-b - sq) / 2.0, 0.0);
      } else {
        const double sq = std::sqrt(-d);
        *y1 = C(-b / 2.0, sq / 2.0);
        *y2 = C(-b / 2.0, -sq / 2.0);
      }
    };
    quadratic(-s, h + g, &y[0], &y[1]);
    quadratic(s, h - g, &y[2], &y[3]);
  }
  int k = 0;
  for (int i = 0; i < 4; ++i) {
    const C z = y[i] - B / 4.0;
    if (!std::isfinite(z.real()) || !std::isfinite(z.imag())) continue;
    if (std::abs(z.imag()) > 1e-3 * (1.0 + std::abs(z.real()))) continue;
    double x = z.real();
    for (int it = 0; it < 3; ++it) {  // Newton polish
      const double f = (((a[0] * x + a[1]) * x + a[2]) * x + a[3]) * x + a[4];
      const double df = ((4 * a[0] * x + 3 * a[1]) * x + 2 * a[2]) * x + a[3];
      if (df == 0.0) break;
      x -= f / df;
    }
    roots[k++] = x;
  }
  return k;
}

int P3P(const Vector3d P[3], const Vector3d f[3], Matrix3d Rs[4], Vector3d ts[4]) {
  const double a2 = (P[1] - P[2]).squaredNorm(), b2 = (P[0] - P[2]).squaredNorm(), c2 = (P[0] - P[1]).squaredNorm();
  if (!(b2 > 0.0) || !(a2 > 0.0) || !(c2 > 0.0)) return 0;
  const double ca = f[1].dot(f[2]), cb = f[0].dot(f[2]), cg = f[0].dot(f[1]);
  const double amc = (a2 - c2) / b2, apc = (a2 + c2) / b2, bmc = (b2 - c2) / b2, bma = (b2 - a2) / b2;
  double A[5];
  A[0] = (amc - 1) * (amc - 1) - 4 * c2 / b2 * ca * ca;
  A[1] = 4 * (amc * (1 - amc) * cb - (1 - apc) * ca * cg + 2 * c2 / b2 * ca * ca * cb);
  A[2] = 2 * (amc * amc - 1 + 2 * amc * amc * cb * cb + 2 * bmc * ca * ca - 4 * apc * ca * cb * cg +
              2 * bma * cg * cg);
  A[3] = 4 * (-amc * (1 + amc) * cb + 2 * a2 / b2 * cg * cg * cb - (1 - apc) * ca * cg);
  A[4] = (1 + amc) * (1 + amc) - 4 * a2 / b2 * cg * cg;
  double vs[4];
  const int nr = QuarticRoots(A, vs);
  int k = 0;
  for (int i = 0; i < nr; ++i) {
    const double v = vs[i];
    const double den = 2 * (cg - v * ca);
    if (std::abs(den) < 1e-14) continue;
    const double u = ((-1 + amc) * v * v - 2 * amc * cb * v + 1 + amc) / den;
    const double q = 1 + v * v - 2 * v * cb;
    if (!(q > 0.0) || !(u > 0.0) || !(v > 0.0)) continue;
    const double s1 = std::sqrt(b2 / q), s2 = u * s1, s3 = v * s1;
    const Vector3d Q[3] = {s1 * f[0], s2 * f[1], s3 * f[2]};
    // The two triangles are congruent: align orthonormal frames built on them (cheaper than an SVD).
    const auto frame = [](const Vector3d* p) {
      Matrix3d F;
      const Vector3d e1 = (p[1] - p[0]).normalized();
      const Vector3d d = p[2] - p[0];
      const Vector3d e2 = (d - d.dot(e1) * e1).normalized();
      F << e1, e2, e1.cross(e2);
      return F;
    };
    Rs[k] = frame(Q) * frame(P).transpose();
    ts[k] = Q[0] - Rs[k] * P[0];
    if (Rs[k].allFinite() && ts[k].allFinite()) ++k;
  }
  return k;
}

int P3PCandidates(const double* X, const double* uv, const int idx[4], const Matrix3d& K, Matrix3d Rs[16],
                  Vector3d ts[16]) {
  const Matrix3d Kinv = K.inverse();
  Vector3d Pm[4], fb[4];
  for (int k = 0; k < 4; ++k) {
    const int i = idx[k];
    Pm[k] = Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]);
    fb[k] = (Kinv * Vector3d(uv[2 * i], uv[2 * i + 1], 1.0)).normalized();
  }
  int total = 0;
  for (int drop = 0; drop < 4; ++drop) {
    Vector3d P[3], f[3];
    for (int k = 0, j = 0; k < 4; ++k)
      if (k != drop) {
        P[j] = Pm[k];
        f[j++] = fb[k];
      }
    total += P3P(P, f, Rs + total, ts + total);
  }
  return total;
}

bool P3PFour(const double* X, const double* uv, const int idx[4], const Matrix3d& K, Matrix3d* R, Vector3d* t) {
  Matrix3d Rs[16];
  Vector3d ts[16];
  const int nc = P3PCandidates(X, uv, idx, K, Rs, ts);
  double best = kInf;
  for (int s = 0; s < nc; ++s) {
    double err = 0.0;
    for (int k = 0; k < 4; ++k) {
      const int i = idx[k];
      const Vector3d q = K * (Rs[s] * Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]) + ts[s]);
      if (!(q(2) > 0.0)) {
        err = kInf;
        break;
      }
      err += (q.head<2>() / q(2) - Vector2d(uv[2 * i], uv[2 * i + 1])).squaredNorm();
    }
    if (err < best) {
      best = err;
      *R = Rs[s];
      *t = ts[s];
    }
  }
  return std::isfinite(best);
}

}  // namespace detail

bool P3P4(const double* object_points, const double* points, const Eigen::Matrix3d& K, Eigen::Matrix3d* R,
          Eigen::Vector3d* t) {
  const int idx[4] = {0, 1, 2, 3};
  return detail::P3PFour(object_points, points, idx, K, R, t);
}

}  // namespace mvpnp
