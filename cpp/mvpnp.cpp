#include "mvpnp.h"

#include <ceres/ceres.h>
#include <ceres/rotation.h>
#include <ceres/tiny_solver.h>
#include <glog/logging.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <complex>
#include <limits>
#include <memory>
#include <numeric>
#include <sstream>
#include <thread>

namespace mvpnp {

int version() { return 2; }

namespace {

using Eigen::Matrix3d;
using Eigen::Matrix4d;
using Eigen::Vector2d;
using Eigen::Vector3d;
using RowMat3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
using RowMat4 = Eigen::Matrix<double, 4, 4, Eigen::RowMajor>;

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kMinDepth = 1e-9;  // m; points closer than this to a camera plane are unusable

// ---------------------------------------------------------------- names in error messages
enum class Field { kPoints, kCov, kValid, kK, kT };

std::string ArgName(Naming naming, Field f, int v) {
  static const char* base[] = {"points", "cov", "valid", "K", "T_cam_ref"};
  const std::string b = base[static_cast<int>(f)];
  switch (naming) {
    case Naming::kMono:
      return b;
    case Naming::kStereo:
      if (f == Field::kK) return "K";
      if (f == Field::kT) return "baseline";
      return (v == 0 ? "left_" : "right_") + b;
    case Naming::kMulti:
    default:
      return b + "[" + std::to_string(v) + "]";
  }
}

std::string AllPointsName(Naming naming) {
  return naming == Naming::kStereo ? "left_points/right_points" : "points";
}

[[noreturn]] void Fail(const std::string& name, const std::string& what) {
  throw InputError(name + ": " + what);
}

std::string Num(double x) {
  std::ostringstream s;
  s.precision(6);
  s << x;
  return s.str();
}

bool AllFinite(const double* p, int k) {
  for (int i = 0; i < k; ++i)
    if (!std::isfinite(p[i])) return false;
  return true;
}

// |R^T R - I| small and det > 0.
bool IsRotation(const Matrix3d& R, double tol = 1e-6) {
  return R.allFinite() && (R.transpose() * R - Matrix3d::Identity()).cwiseAbs().maxCoeff() <= tol &&
         R.determinant() > 0.0;
}

// Rigid (R, t) minimising sum |R src_i + t - dst_i|^2.
void Kabsch(const std::vector<Vector3d>& src, const std::vector<Vector3d>& dst, Matrix3d* R,
            Vector3d* t) {
  const int n = static_cast<int>(src.size());
  Vector3d ms = Vector3d::Zero(), md = Vector3d::Zero();
  for (int i = 0; i < n; ++i) {
    ms += src[i];
    md += dst[i];
  }
  ms /= n;
  md /= n;
  Matrix3d H = Matrix3d::Zero();
  for (int i = 0; i < n; ++i) H += (dst[i] - md) * (src[i] - ms).transpose();
  Eigen::JacobiSVD<Matrix3d> svd(H, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Matrix3d D = Matrix3d::Identity();
  D(2, 2) = (svd.matrixU() * svd.matrixV().transpose()).determinant() < 0 ? -1.0 : 1.0;
  *R = svd.matrixU() * D * svd.matrixV().transpose();
  *t = md - *R * ms;
}

// ---------------------------------------------------------------- EPnP (Lepetit et al. 2009)
// Follows the structure of OpenCV's epnp.cpp so results agree with cv2.SOLVEPNP_EPNP.
struct EpnpSolver {
  int n;
  std::vector<Vector3d> pws;  // model points
  std::vector<Vector2d> us;   // image points, centred pseudo-pixels (fx * x_n, fy * y_n)
  double fu, fv;
  std::vector<Eigen::Vector4d> alphas;
  Vector3d cws[4];

  void ChooseControlPoints() {
    cws[0].setZero();
    for (const auto& p : pws) cws[0] += p;
    cws[0] /= n;
    Matrix3d S = Matrix3d::Zero();
    for (const auto& p : pws) S += (p - cws[0]) * (p - cws[0]).transpose();
    Eigen::SelfAdjointEigenSolver<Matrix3d> es(S);  // ascending eigenvalues
    for (int i = 1; i < 4; ++i) {
      const int k = 3 - i;  // descending order, as the SVD in OpenCV
      const double s = std::sqrt(std::max(es.eigenvalues()(k), 0.0) / n);
      cws[i] = cws[0] + s * es.eigenvectors().col(k);
    }
  }

  void ComputeBarycentric() {
    Matrix3d CC;
    for (int i = 0; i < 3; ++i) CC.col(i) = cws[i + 1] - cws[0];
    // Pseudo-inverse, as OpenCV's cvInvert(CV_SVD): planar sets keep a usable basis.
    Eigen::JacobiSVD<Matrix3d> svd(CC, Eigen::ComputeFullU | Eigen::ComputeFullV);
    Vector3d sv = svd.singularValues();
    Vector3d inv;
    for (int i = 0; i < 3; ++i) inv(i) = sv(i) > 1e-12 * sv(0) ? 1.0 / sv(i) : 0.0;
    const Matrix3d CCinv = svd.matrixV() * inv.asDiagonal() * svd.matrixU().transpose();
    alphas.resize(n);
    for (int i = 0; i < n; ++i) {
      const Vector3d a = CCinv * (pws[i] - cws[0]);
      alphas[i] << 1.0 - a.sum(), a(0), a(1), a(2);
    }
  }

  Eigen::Matrix<double, 12, 12> MtM() const {
    Eigen::Matrix<double, 12, 12> A = Eigen::Matrix<double, 12, 12>::Zero();
    Eigen::Matrix<double, 1, 12> r1, r2;
    for (int i = 0; i < n; ++i) {
      for (int j = 0; j < 4; ++j) {
        const double a = alphas[i](j);
        r1(3 * j) = a * fu;
        r1(3 * j + 1) = 0.0;
        r1(3 * j + 2) = -a * us[i](0);
        r2(3 * j) = 0.0;
        r2(3 * j + 1) = a * fv;
        r2(3 * j + 2) = -a * us[i](1);
      }
      A.noalias() += r1.transpose() * r1;
      A.noalias() += r2.transpose() * r2;
    }
    return A;
  }

  static constexpr int kPairs[6][2] = {{0, 1}, {0, 2}, {0, 3}, {1, 2}, {1, 3}, {2, 3}};

  // R, t from betas; returns mean reprojection error (pseudo-pixels).
  double ComputeRt(const Eigen::Matrix<double, 12, 4>& V, const Eigen::Vector4d& betas, Matrix3d* R,
                   Vector3d* t) const {
    Eigen::Matrix<double, 12, 1> c = V * betas;
    std::vector<Vector3d> pcs(n);
    for (int i = 0; i < n; ++i) {
      pcs[i].setZero();
      for (int j = 0; j < 4; ++j) pcs[i] += alphas[i](j) * c.segment<3>(3 * j);
    }
    if (pcs[0](2) < 0.0)
      for (auto& p : pcs) p = -p;
    Kabsch(pws, pcs, R, t);
    double err = 0.0;
    for (int i = 0; i < n; ++i) {
      const Vector3d q = *R * pws[i] + *t;
      const double ue = fu * q(0) / q(2), ve = fv * q(1) / q(2);
      err += std::hypot(us[i](0) - ue, us[i](1) - ve);
    }
    return err / n;
  }

  static void GaussNewton(const Eigen::Matrix<double, 6, 10>& L, const Eigen::Matrix<double, 6, 1>& rho,
                          Eigen::Vector4d* betas) {
    for (int it = 0; it < 5; ++it) {
      Eigen::Matrix<double, 6, 4> A;
      Eigen::Matrix<double, 6, 1> b;
      const Eigen::Vector4d& x = *betas;
      for (int i = 0; i < 6; ++i) {
        const auto l = L.row(i);
        A(i, 0) = 2 * l(0) * x(0) + l(1) * x(1) + l(3) * x(2) + l(6) * x(3);
        A(i, 1) = l(1) * x(0) + 2 * l(2) * x(1) + l(4) * x(2) + l(7) * x(3);
        A(i, 2) = l(3) * x(0) + l(4) * x(1) + 2 * l(5) * x(2) + l(8) * x(3);
        A(i, 3) = l(6) * x(0) + l(7) * x(1) + l(8) * x(2) + 2 * l(9) * x(3);
        b(i) = rho(i) - (l(0) * x(0) * x(0) + l(1) * x(0) * x(1) + l(2) * x(1) * x(1) +
                         l(3) * x(0) * x(2) + l(4) * x(1) * x(2) + l(5) * x(2) * x(2) +
                         l(6) * x(0) * x(3) + l(7) * x(1) * x(3) + l(8) * x(2) * x(3) +
                         l(9) * x(3) * x(3));
      }
      // Least squares A dx = b (OpenCV: qr_solve) by the normal equations, 4x4: several times cheaper
      // than a QR of the 6x4 A and the same solution for a full-rank A; QR where it is not.
      const Eigen::Matrix4d AtA = A.transpose() * A;
      const Eigen::LLT<Eigen::Matrix4d> llt(AtA);
      Eigen::Vector4d dx;
      if (llt.info() == Eigen::Success) dx = llt.solve(A.transpose() * b);
      if (llt.info() != Eigen::Success || !dx.allFinite()) dx = Eigen::HouseholderQR<Eigen::Matrix<double, 6, 4>>(A).solve(b);
      *betas += dx;
    }
  }

  bool Run(Matrix3d* R_out, Vector3d* t_out) {
    ChooseControlPoints();
    ComputeBarycentric();
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix<double, 12, 12>> es(MtM());
    if (es.info() != Eigen::Success) return false;
    const Eigen::Matrix<double, 12, 4> V = es.eigenvectors().leftCols<4>();  // smallest first

    Eigen::Matrix<double, 6, 10> L;
    for (int i = 0; i < 6; ++i) {
      Vector3d d[4];
      for (int k = 0; k < 4; ++k)
        d[k] = V.col(k).segment<3>(3 * kPairs[i][0]) - V.col(k).segment<3>(3 * kPairs[i][1]);
      L(i, 0) = d[0].dot(d[0]);
      L(i, 1) = 2 * d[0].dot(d[1]);
      L(i, 2) = d[1].dot(d[1]);
      L(i, 3) = 2 * d[0].dot(d[2]);
      L(i, 4) = 2 * d[1].dot(d[2]);
      L(i, 5) = d[2].dot(d[2]);
      L(i, 6) = 2 * d[0].dot(d[3]);
      L(i, 7) = 2 * d[1].dot(d[3]);
      L(i, 8) = 2 * d[2].dot(d[3]);
      L(i, 9) = d[3].dot(d[3]);
    }
    Eigen::Matrix<double, 6, 1> rho;
    for (int i = 0; i < 6; ++i) rho(i) = (cws[kPairs[i][0]] - cws[kPairs[i][1]]).squaredNorm();

    double best = kInf;
    Matrix3d R;
    Vector3d t;
    for (int approx = 1; approx <= 3; ++approx) {
      Eigen::Vector4d betas = Eigen::Vector4d::Zero();
      if (approx == 1) {
        Eigen::Matrix<double, 6, 4> L4;
        L4 << L.col(0), L.col(1), L.col(3), L.col(6);
        const Eigen::Vector4d b4 = Eigen::ColPivHouseholderQR<Eigen::Matrix<double, 6, 4>>(L4).solve(rho);
        if (b4(0) < 0) {
          betas(0) = std::sqrt(-b4(0));
          betas.tail<3>() = -b4.tail<3>() / betas(0);
        } else {
          betas(0) = std::sqrt(b4(0));
          betas.tail<3>() = b4.tail<3>() / betas(0);
        }
      } else {
        Eigen::Matrix<double, 5, 1> b = Eigen::Matrix<double, 5, 1>::Zero();
        if (approx == 2) {
          const Eigen::Matrix<double, 6, 3> L3 = L.leftCols<3>();
          b.head<3>() = Eigen::ColPivHouseholderQR<Eigen::Matrix<double, 6, 3>>(L3).solve(rho);
        } else {
          const Eigen::Matrix<double, 6, 5> L5 = L.leftCols<5>();
          b = Eigen::ColPivHouseholderQR<Eigen::Matrix<double, 6, 5>>(L5).solve(rho);
        }
        if (b(0) < 0) {
          betas(0) = std::sqrt(-b(0));
          betas(1) = b(2) < 0 ? std::sqrt(-b(2)) : 0.0;
        } else {
          betas(0) = std::sqrt(b(0));
          betas(1) = b(2) > 0 ? std::sqrt(b(2)) : 0.0;
        }
        if (b(1) < 0) betas(0) = -betas(0);
        if (approx == 3) betas(2) = betas(0) != 0.0 ? b(3) / betas(0) : 0.0;
      }
      if (!betas.allFinite()) continue;
      GaussNewton(L, rho, &betas);
      if (!betas.allFinite()) continue;
      Matrix3d Ri;
      Vector3d ti;
      const double err = ComputeRt(V, betas, &Ri, &ti);
      if (std::isfinite(err) && Ri.allFinite() && ti.allFinite() && err < best) {
        best = err;
        R = Ri;
        t = ti;
      }
    }
    if (!std::isfinite(best)) return false;
    *R_out = R;
    *t_out = t;
    return true;
  }
};
constexpr int EpnpSolver::kPairs[6][2];

bool EpnpIndexed(const double* X, const double* uv, const std::vector<int>& idx, const Matrix3d& K,
                 Matrix3d* R, Vector3d* t) {
  const int n = static_cast<int>(idx.size());
  if (n < 4) return false;
  EpnpSolver s;
  s.n = n;
  s.fu = K(0, 0);
  s.fv = K(1, 1);
  const Matrix3d Kinv = K.inverse();
  s.pws.resize(n);
  s.us.resize(n);
  for (int k = 0; k < n; ++k) {
    const int i = idx[k];
    s.pws[k] = Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]);
    const Vector3d h = Kinv * Vector3d(uv[2 * i], uv[2 * i + 1], 1.0);
    s.us[k] = Vector2d(s.fu * h(0) / h(2), s.fv * h(1) / h(2));
  }
  return s.Run(R, t) && R->allFinite() && t->allFinite();
}

// ---------------------------------------------------------------- P3P (Grunert, as in Haralick et al. 1994)
// Real roots of a4 x^4 + ... + a0 (Ferrari's closed form in complex arithmetic, then Newton polish;
// nearly-real pairs are kept, noise makes them complex). Closed form: an eigen-solver of the
// companion matrix costs about 1 us per quartic, more than the rest of the initialisation.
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

// Up to 4 poses (model -> camera) from 3 model points and their unit bearing vectors.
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

// P3P on each triple of 4 points: up to 16 candidate poses (model -> camera).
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

// Classic PnP on exactly 4 points: P3P on each triple, the pose with the lowest reprojection error
// on all 4 wins (disambiguation by the remaining point).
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

// ---------------------------------------------------------------- the Ceres residual
struct Observation {
  double X[3];   // model point, m
  double uv[2];  // observed, px
  double W[4];   // residual weight, row-major 2x2: r_weighted = W r
  double Rv[9];  // camera_v <- reference rotation, row-major
  double tv[3];
  double K[5];   // fx, skew, cx, fy, cy
  bool identity_view;
};

struct ReprojectionResidual {
  const Observation* o;
  template <typename T>
  bool operator()(const T* aa, const T* t, T* res) const {
    const T X[3] = {T(o->X[0]), T(o->X[1]), T(o->X[2])};
    T p[3];
    ceres::AngleAxisRotatePoint(aa, X, p);
    p[0] += t[0];
    p[1] += t[1];
    p[2] += t[2];
    T q[3];
    if (o->identity_view) {
      q[0] = p[0];
      q[1] = p[1];
      q[2] = p[2];
    } else {
      const double* Rv = o->Rv;
      for (int r = 0; r < 3; ++r) q[r] = Rv[3 * r] * p[0] + Rv[3 * r + 1] * p[1] + Rv[3 * r + 2] * p[2] + o->tv[r];
    }
    if (!(q[2] > T(kMinDepth))) return false;  // behind the camera: Ceres rejects the step
    const T x = q[0] / q[2], y = q[1] / q[2];
    const T r0 = o->K[0] * x + o->K[1] * y + o->K[2] - o->uv[0];
    const T r1 = o->K[3] * y + o->K[4] - o->uv[1];
    res[0] = o->W[0] * r0 + o->W[1] * r1;
    res[1] = o->W[2] * r0 + o->W[3] * r1;
    return true;
  }
};

using ReprojectionCost = ceres::AutoDiffCostFunction<ReprojectionResidual, 2, 3, 3>;

// ---------------------------------------------------------------- no robust loss: ceres::TinySolver
// Without a robust loss the problem is a plain 6-parameter least-squares problem. Building a
// ceres::Problem for it costs more than solving it, so it is minimised by ceres::TinySolver, Ceres'
// dense Levenberg-Marquardt for small problems (Jacobi scaling, 6x6 normal equations by LDLT; its
// buffers, kept per thread, are reallocated only when the number of residuals changes), with the
// analytic Jacobian below. The same parameters as the robust path: angle-axis, translation.
struct LmObs {
  double X[3];   // model point, m
  double uv[2];  // observed, px
  double W[4];   // residual weight, row-major 2x2
};

struct LmView {
  Matrix3d R;    // camera_v <- reference
  Vector3d t;
  double K[5];   // fx, skew, cx, fy, cy
  bool identity;   // R == I (every view of a rectified stereo rig)
  int begin, end;  // its observations
};

// TinySolver functor: residual 2k, 2k+1 = W_k r_k of observation k; jacobian column-major (2n x 6).
struct PoseResiduals {
  using Scalar = double;
  enum { NUM_RESIDUALS = Eigen::Dynamic, NUM_PARAMETERS = 6 };
  const LmObs* obs;
  const LmView* views;
  int n_views;
  int n_obs;

  int NumResiduals() const { return 2 * n_obs; }

  // False when a point is not in front of its camera. TinySolver ignores the return value of a
  // trial step's evaluation, so the residuals are then NaN: the step's cost change is NaN and
  // TinySolver rejects it (as Ceres rejects a step whose residual evaluation fails).
  bool operator()(const double* x, double* residuals, double* jacobian) const {
    Matrix3d R, dR[3];
    if (jacobian != nullptr) {
      using Jet3 = ceres::Jet<double, 3>;
      const Jet3 aa[3] = {Jet3(x[0], 0), Jet3(x[1], 1), Jet3(x[2], 2)};
      Jet3 Rj[9];
      ceres::AngleAxisToRotationMatrix(aa, ceres::RowMajorAdapter3x3(Rj));
      for (int i = 0; i < 9; ++i) {
        R(i / 3, i % 3) = Rj[i].a;
        for (int k = 0; k < 3; ++k) dR[k](i / 3, i % 3) = Rj[i].v[k];
      }
    } else {
      double Rr[9];
      ceres::AngleAxisToRotationMatrix(x, ceres::RowMajorAdapter3x3(Rr));
      R = Eigen::Map<const RowMat3>(Rr);
    }
    const Vector3d t(x[3], x[4], x[5]);
    const int m = 2 * n_obs;  // column stride of the jacobian
    for (int v = 0; v < n_views; ++v) {
      const LmView& view = views[v];
      const Matrix3d M = view.R * R;
      Matrix3d dM[3];
      if (jacobian != nullptr)
        for (int k = 0; k < 3; ++k) dM[k] = view.R * dR[k];
      const Vector3d cv = view.R * t + view.t;
      const double* K = view.K;
      for (int k = view.begin; k < view.end; ++k) {
        const LmObs& o = obs[k];
        const Eigen::Map<const Vector3d> X(o.X);
        const Vector3d q = M * X + cv;
        if (!(q(2) > kMinDepth)) {
          std::fill(residuals, residuals + m, std::numeric_limits<double>::quiet_NaN());
          return false;
        }
        const double iz = 1.0 / q(2);
        const double xn = q(0) * iz, yn = q(1) * iz;
        const double r0 = K[0] * xn + K[1] * yn + (K[2] - o.uv[0]);
        const double r1 = K[3] * yn + (K[4] - o.uv[1]);
        residuals[2 * k] = o.W[0] * r0 + o.W[1] * r1;
        residuals[2 * k + 1] = o.W[2] * r0 + o.W[3] * r1;
        if (jacobian == nullptr) continue;
        // A = W dr/dq (2x3); J = A [dq/daa | dq/dt] (2x6) with dq/dt = R_v.
        const double d00 = K[0] * iz, d01 = K[1] * iz, d02 = -(K[0] * xn + K[1] * yn) * iz;
        const double d11 = K[3] * iz, d12 = -K[3] * yn * iz;
        const double A[2][3] = {{o.W[0] * d00, o.W[0] * d01 + o.W[1] * d11, o.W[0] * d02 + o.W[1] * d12},
                                {o.W[2] * d00, o.W[2] * d01 + o.W[3] * d11, o.W[2] * d02 + o.W[3] * d12}};
        const Vector3d u[3] = {dM[0] * X, dM[1] * X, dM[2] * X};
        for (int r = 0; r < 2; ++r) {
          double* J = jacobian + 2 * k + r;  // row 2k + r; column j at J[j * m]
          for (int j = 0; j < 3; ++j) J[j * m] = A[r][0] * u[j](0) + A[r][1] * u[j](1) + A[r][2] * u[j](2);
          if (view.identity) {
            for (int j = 0; j < 3; ++j) J[(3 + j) * m] = A[r][j];
          } else {
            for (int j = 0; j < 3; ++j)
              J[(3 + j) * m] = A[r][0] * view.R(0, j) + A[r][1] * view.R(1, j) + A[r][2] * view.R(2, j);
          }
        }
      }
    }
    return true;
  }
};

using PoseSolver = ceres::TinySolver<PoseResiduals>;

// TinySolver's stopping tests (values as on the robust path): max |J_s^T f| with the Jacobi-scaled
// Jacobian J_s; |dx| <= tol * (|x| + tol); and |2 * cost change| < tol, which unlike Ceres'
// function_tolerance is absolute (squared weighted px). Its default 1e-6 for the latter stops
// noise-free solves at costs ~1e-12 and ~2e-7 deg of rotation; the function test is the one that ends
// most solves, so 1e-10 costs about 0.5 us per solve over 1e-8 and buys margin for small costs.
constexpr double kTinyGradientTolerance = 1e-10;
constexpr double kTinyParameterTolerance = 1e-10;
constexpr double kTinyFunctionTolerance = 1e-10;

// Per-thread pool of observations and their cost functions, reused across solves.
struct Slot {
  Observation obs;
  ReprojectionCost cost;
  Slot() : cost(new ReprojectionResidual{&obs}) {}
};

struct ThreadResources {
  std::vector<std::unique_ptr<Slot>> slots;
  std::vector<LmObs> lm_obs;
  std::vector<LmView> lm_views;
  std::vector<double> lm_residuals;
  PoseSolver pose_solver;  // keeps its buffers between solves of the same size
  std::unique_ptr<ceres::Context> context{ceres::Context::Create()};
  Slot* Get(size_t i) {
    while (slots.size() <= i) slots.emplace_back(new Slot());
    return slots[i].get();
  }
};

ThreadResources& Resources() {
  thread_local ThreadResources r;
  return r;
}

void QuietGlog() {
  static const bool once = [] {
    if (FLAGS_minloglevel < google::GLOG_ERROR) FLAGS_minloglevel = google::GLOG_ERROR;
    return true;
  }();
  (void)once;
}

// ---------------------------------------------------------------- validated views
struct View {
  const double* points;
  const double* cov;
  Matrix3d K;
  Matrix3d R;  // camera_v <- reference
  Vector3d t;
  std::vector<int> valid_idx;  // keypoints usable in this view
  std::vector<double> trace;   // covariance trace per valid_idx entry
  std::vector<Eigen::Matrix2d> W;  // residual weight per valid_idx entry
  double score = kInf;
  bool rejected = false;
};

// Model point, observation and residual weight of usable keypoint j of a view (both solver paths).
template <class Obs>
void FillPointAndWeight(const double* X, const View& view, size_t j, Obs* ob) {
  const int i = view.valid_idx[j];
  for (int c = 0; c < 3; ++c) ob->X[c] = X[3 * i + c];
  ob->uv[0] = view.points[2 * i];
  ob->uv[1] = view.points[2 * i + 1];
  const Eigen::Matrix2d& W = view.W[j];
  ob->W[0] = W(0, 0);
  ob->W[1] = W(0, 1);
  ob->W[2] = W(1, 0);
  ob->W[3] = W(1, 1);
}

void CheckOptions(const Options& o) {
  if (static_cast<int>(o.weighting) < 0 || static_cast<int>(o.weighting) > 2)
    Fail("weighting", "unknown value");
  if (static_cast<int>(o.init) < 0 || static_cast<int>(o.init) > 4) Fail("init", "unknown value");
  if (static_cast<int>(o.loss) < 0 || static_cast<int>(o.loss) > 2) Fail("loss", "unknown value");
  if (!(o.reject_ratio >= 1.0)) Fail("reject_ratio", "must be >= 1 (inf disables), got " + Num(o.reject_ratio));
  if (!(o.loss_scale > 0.0) || !std::isfinite(o.loss_scale))
    Fail("loss_scale_px", "must be finite and > 0, got " + Num(o.loss_scale));
  if (o.max_iterations < 1) Fail("max_iterations", "must be >= 1, got " + std::to_string(o.max_iterations));
  if (o.has_initial_pose) {
    if (!IsRotation(o.initial_R)) Fail("initial_pose", "rotation must be finite and orthonormal with det +1");
    if (!o.initial_t.allFinite()) Fail("initial_pose", "translation must be finite");
  }
  if (o.init == Init::kGiven && !o.has_initial_pose)
    Fail("initial_pose", "required for init='given'");
}

View MakeView(const ViewData& d, int v, int n, bool has_cov, const Options& o) {
  const Naming nm = o.naming;
  View view;
  if (d.K == nullptr) Fail(ArgName(nm, Field::kK, v), "missing");
  if (d.T_cam_ref == nullptr) Fail(ArgName(nm, Field::kT, v), "missing");
  if (d.points == nullptr) Fail(ArgName(nm, Field::kPoints, v), "missing");
  if (has_cov != (d.cov != nullptr))
    Fail(ArgName(nm, Field::kCov, v), "covariances must be given for every view or for none");
  // Names are built only on failure (they cost a heap allocation each).
  const auto kname = [&] { return ArgName(nm, Field::kK, v); };
  if (!AllFinite(d.K, 9)) Fail(kname(), "must be finite");
  view.K = Eigen::Map<const RowMat3>(d.K);
  if (view.K(2, 0) != 0.0 || view.K(2, 1) != 0.0 || view.K(2, 2) != 1.0 || view.K(1, 0) != 0.0)
    Fail(kname(), "must be upper triangular with last row (0, 0, 1)");
  if (!(view.K(0, 0) > 0.0) || !(view.K(1, 1) > 0.0)) Fail(kname(), "focal lengths must be > 0");
  const auto tname = [&] { return ArgName(nm, Field::kT, v); };
  if (!AllFinite(d.T_cam_ref, 16)) Fail(tname(), "must be finite");
  const Matrix4d T = Eigen::Map<const RowMat4>(d.T_cam_ref);
  if ((T.row(3) - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() > 1e-9)
    Fail(tname(), "last row must be (0, 0, 0, 1)");
  view.R = T.topLeftCorner<3, 3>();
  view.t = T.topRightCorner<3, 1>();
  if (!IsRotation(view.R)) Fail(tname(), "rotation part must be orthonormal with det +1");

  view.points = d.points;
  view.cov = d.cov;
  const auto pname = [&] { return ArgName(nm, Field::kPoints, v); };
  const auto cname = [&] { return ArgName(nm, Field::kCov, v); };
  view.valid_idx.reserve(n);
  view.trace.reserve(n);
  view.W.reserve(n);
  for (int i = 0; i < n; ++i) {
    if (d.valid != nullptr && d.valid[i] == 0) continue;
    if (!std::isfinite(d.points[2 * i]) || !std::isfinite(d.points[2 * i + 1]))
      Fail(pname(), "keypoint " + std::to_string(i) + " is not finite (mark it invalid instead)");
    Eigen::Matrix2d Wi = Eigen::Matrix2d::Identity();
    double tr = 0.0;
    if (has_cov) {
      const double* c = d.cov + 4 * i;
      const auto at = [&] { return "keypoint " + std::to_string(i); };
      if (!AllFinite(c, 4)) Fail(cname(), at() + ": covariance is not finite");
      const double scale = std::abs(c[0]) + std::abs(c[3]);
      if (std::abs(c[1] - c[2]) > 1e-6 * scale) Fail(cname(), at() + ": covariance is not symmetric");
      const double a = c[0], b = 0.5 * (c[1] + c[2]), e = c[3];
      const double det = a * e - b * b;
      if (!(a > 0.0) || !(e > 0.0) || !(det > 1e-12 * a * e))
        Fail(cname(), at() + ": covariance is not positive definite");
      tr = a + e;
      if (o.weighting != Weighting::kNone) {
        // Sigma^-1 = [[e, -b], [-b, a]] / det
        const double ia = e / det, ib = -b / det, ie = a / det;
        if (o.weighting == Weighting::kInverseCov) {
          Wi << ia, ib, ib, ie;
        } else {
          // Sigma^-1 = L L^T (lower L); residual L^T r has |L^T r|^2 = r^T Sigma^-1 r.
          const double l00 = std::sqrt(ia), l10 = ib / l00, l11 = std::sqrt(ie - l10 * l10);
          Wi << l00, l10, 0.0, l11;
        }
        if (!Wi.allFinite()) Fail(cname(), at() + ": covariance is too ill-conditioned to invert");
      }
    }
    view.valid_idx.push_back(i);
    view.trace.push_back(tr);
    view.W.push_back(Wi);
  }
  if (has_cov && !view.valid_idx.empty()) {
    // Sum of the 4 smallest traces (fewer: scaled to 4), without sorting a copy.
    double lo[4];
    int k = 0;
    for (double tr : view.trace) {
      int j;
      if (k < 4) {
        j = k++;
      } else if (tr < lo[3]) {
        j = 3;
      } else {
        continue;
      }
      lo[j] = tr;
      for (; j > 0 && lo[j] < lo[j - 1]; --j) std::swap(lo[j], lo[j - 1]);
    }
    view.score = (lo[0] + (k > 1 ? lo[1] : 0.0) + (k > 2 ? lo[2] : 0.0) + (k > 3 ? lo[3] : 0.0)) * 4.0 / k;
  }
  return view;
}

// Pose of the object in the reference frame from a pose in camera v.
void CameraToReference(const View& view, const Matrix3d& Rc, const Vector3d& tc, Matrix3d* R, Vector3d* t) {
  *R = view.R.transpose() * Rc;
  *t = view.R.transpose() * (tc - view.t);
}

// 0.5 * sum |W r|^2 over the usable observations of views not rejected (inf if a point is behind).
// Stops early, returning a partial sum >= bound, once the cost cannot fall below bound.
double WeightedCost(const double* X, const std::vector<View>& views, const Matrix3d& R, const Vector3d& t,
                    double bound = kInf) {
  double cost = 0.0;
  for (const View& view : views) {
    if (view.rejected) continue;
    const Matrix3d Rv = view.R * R;
    const Vector3d tv = view.R * t + view.t;
    for (size_t j = 0; j < view.valid_idx.size(); ++j) {
      const int i = view.valid_idx[j];
      const Vector3d q = Rv * Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]) + tv;
      if (!(q(2) > kMinDepth)) return kInf;
      const Vector3d h = view.K * (q / q(2));
      const Vector2d r = h.head<2>() - Vector2d(view.points[2 * i], view.points[2 * i + 1]);
      cost += 0.5 * (view.W[j] * r).squaredNorm();
      if (cost >= bound) return cost;
    }
  }
  return cost;
}

void TriangulateInit(const double* X, int n, const std::vector<View>& views, const std::vector<ViewData>& data,
                     Matrix3d* R, Vector3d* t) {
  if (views.size() != 2) Fail("init", "'triangulate' needs exactly 2 views, got " + std::to_string(views.size()));
  const View &a = views[0], &b = views[1];
  const Matrix3d Rrel = b.R * a.R.transpose();
  const Vector3d trel = b.t - Rrel * a.t;
  const double tol = 1e-9;
  const bool rectified = (Rrel - Matrix3d::Identity()).cwiseAbs().maxCoeff() <= tol &&
                         std::abs(trel(1)) <= tol * std::abs(trel(0)) + 1e-12 &&
                         std::abs(trel(2)) <= tol * std::abs(trel(0)) + 1e-12 && trel(0) != 0.0 &&
                         (a.K - b.K).cwiseAbs().maxCoeff() <= tol * a.K.cwiseAbs().maxCoeff() && a.K(0, 1) == 0.0;
  if (!rectified)
    Fail("init", "'triangulate' needs a rectified horizontal stereo pair (same K, no skew, T_right T_left^-1 = [I | (-b, 0, 0)])");
  const double baseline = -trel(0);
  const double fx = a.K(0, 0), fy = a.K(1, 1), cx = a.K(0, 2), cy = a.K(1, 2);
  const auto va = [&](int i) { return data[0].valid == nullptr || data[0].valid[i] != 0; };
  const auto vb = [&](int i) { return data[1].valid == nullptr || data[1].valid[i] != 0; };
  std::vector<Vector3d> src, dst;
  for (int i = 0; i < n; ++i) {
    if (!va(i) || !vb(i)) continue;
    const double ul = a.points[2 * i], vl = a.points[2 * i + 1];
    const double ur = b.points[2 * i], vr = b.points[2 * i + 1];
    const double Z = fx * baseline / (ul - ur);
    if (!(Z > kMinDepth) || !std::isfinite(Z)) continue;
    const Vector3d pc((ul - cx) * Z / fx, (0.5 * (vl + vr) - cy) * Z / fy, Z);
    src.emplace_back(X[3 * i], X[3 * i + 1], X[3 * i + 2]);
    dst.push_back(a.R.transpose() * (pc - a.t));
  }
  if (src.size() < 3)
    Fail("init", "'triangulate' needs >= 3 keypoints valid in both views with positive depth, got " +
                     std::to_string(src.size()));
  Kabsch(src, dst, R, t);
  if (!R->allFinite() || !t->allFinite()) Fail("object_points", "degenerate keypoint configuration for 'triangulate'");
}

}  // namespace

bool Epnp(const double* object_points, const double* points, int n, const Matrix3d& K, Matrix3d* R, Vector3d* t) {
  std::vector<int> idx(n);
  std::iota(idx.begin(), idx.end(), 0);
  return EpnpIndexed(object_points, points, idx, K, R, t);
}

bool P3P4(const double* object_points, const double* points, const Matrix3d& K, Matrix3d* R, Vector3d* t) {
  const int idx[4] = {0, 1, 2, 3};
  return P3PFour(object_points, points, idx, K, R, t);
}

Result Solve(const double* X, int n, const std::vector<ViewData>& data, const Options& o) {
  QuietGlog();
  CheckOptions(o);
  const int V = static_cast<int>(data.size());
  if (V < 1) Fail(AllPointsName(o.naming), "at least one view is needed");
  if (X == nullptr) Fail("object_points", "missing");
  if (n < 4) Fail("object_points", "at least 4 keypoints are needed, got " + std::to_string(n));
  if (!AllFinite(X, 3 * n)) Fail("object_points", "must be finite");
  {
    // Collinear or coincident keypoints leave the pose undetermined.
    Vector3d m = Vector3d::Zero();
    for (int i = 0; i < n; ++i) m += Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]);
    m /= n;
    Matrix3d S = Matrix3d::Zero();
    for (int i = 0; i < n; ++i) {
      const Vector3d d = Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]) - m;
      S += d * d.transpose();
    }
    const Vector3d ev = Eigen::SelfAdjointEigenSolver<Matrix3d>(S, Eigen::EigenvaluesOnly).eigenvalues();
    if (!(ev(2) > 0.0) || !(ev(1) > 1e-10 * ev(2)))
      Fail("object_points", "keypoints are coincident or collinear; the pose is not determined");
  }
  const bool has_cov = data[0].cov != nullptr;

  std::vector<View> views;
  views.reserve(V);
  for (int v = 0; v < V; ++v) views.push_back(MakeView(data[v], v, n, has_cov, o));

  // View rejection (thesis 3.1.1): drop the worst view when its score > ratio * best. The best view
  // is the one the initialisation solves alone, so only a view with >= 4 usable keypoints can be it;
  // otherwise rejection could leave fewer than 4 observations.
  int best = -1, worst = -1;
  for (int v = 0; v < V; ++v) {
    if (!std::isfinite(views[v].score)) continue;
    if (views[v].valid_idx.size() >= 4 && (best < 0 || views[v].score < views[best].score)) best = v;
    if (worst < 0 || views[v].score > views[worst].score) worst = v;
  }
  if (best >= 0 && worst != best && views[worst].score > o.reject_ratio * views[best].score)
    views[worst].rejected = true;

  int n_obs = 0;
  for (const auto& view : views)
    if (!view.rejected) n_obs += static_cast<int>(view.valid_idx.size());
  if (n_obs < 4)
    Fail(AllPointsName(o.naming), std::to_string(n_obs) +
                                      " usable keypoint observations (valid, in views not rejected), at least 4 needed");

  // Initialisation.
  Init init = o.init;
  if (init == Init::kAuto) init = o.has_initial_pose ? Init::kGiven : (has_cov ? Init::kLowestVariance : Init::kEpnp);
  if (init == Init::kLowestVariance && !has_cov) Fail("init", "'lowest_variance' needs covariances");
  Result res;
  Matrix3d R0;
  Vector3d t0;
  if (init == Init::kGiven) {
    R0 = o.initial_R;
    t0 = o.initial_t;
    res.init = "given";
  } else if (init == Init::kTriangulate) {
    TriangulateInit(X, n, views, data, &R0, &t0);
    res.init = "triangulate";
  } else {
    // Best view with >= 4 usable keypoints: lowest score with covariances, else the most keypoints.
    int iv = -1;
    for (int v = 0; v < V; ++v) {
      const View& view = views[v];
      if (view.rejected || view.valid_idx.size() < 4) continue;
      if (iv < 0 || (has_cov ? view.score < views[iv].score : view.valid_idx.size() > views[iv].valid_idx.size())) iv = v;
    }
    const std::string which = init == Init::kEpnp ? "epnp" : "lowest_variance";
    if (iv < 0) Fail(AllPointsName(o.naming), "no view has 4 usable keypoints, needed by init='" + which + "'");
    const View& view = views[iv];
    Matrix3d Rc;
    Vector3d tc;
    bool ok = false;
    if (init == Init::kLowestVariance) {
      std::vector<int> order(view.valid_idx.size());
      std::iota(order.begin(), order.end(), 0);
      std::partial_sort(order.begin(), order.begin() + 4, order.end(),
                        [&](int a, int b) { return view.trace[a] < view.trace[b]; });
      int idx[4];
      for (int k = 0; k < 4; ++k) idx[k] = view.valid_idx[order[k]];
      // P3P on the 4 lowest-variance keypoints; the candidate with the lowest weighted cost over
      // every usable observation wins (disambiguation that also uses the other keypoints).
      Matrix3d Rs[16];
      Vector3d ts[16];
      const int nc = P3PCandidates(X, view.points, idx, view.K, Rs, ts);
      double best_cost = kInf;
      for (int c = 0; c < nc; ++c) {
        Matrix3d Rr;
        Vector3d tr;
        CameraToReference(view, Rs[c], ts[c], &Rr, &tr);
        const double cost = WeightedCost(X, views, Rr, tr, best_cost);
        if (cost < best_cost) {
          best_cost = cost;
          Rc = Rs[c];
          tc = ts[c];
        }
      }
      ok = std::isfinite(best_cost);
      res.init = "lowest_variance";
    }
    if (!ok) {  // EPnP on all of the view's keypoints (also the fallback for a degenerate 4-point set)
      ok = EpnpIndexed(X, view.points, view.valid_idx, view.K, &Rc, &tc);
      res.init = "epnp";
    }
    if (!ok) Fail("object_points", "degenerate keypoint configuration: EPnP failed");
    CameraToReference(view, Rc, tc, &R0, &t0);
  }

  double pose[6];
  ceres::RotationMatrixToAngleAxis(R0.data(), pose);  // Eigen storage is column-major, as Ceres expects
  pose[3] = t0(0);
  pose[4] = t0(1);
  pose[5] = t0(2);
  ThreadResources& tr = Resources();
  bool minimizer_converged = false;
  if (o.loss == Loss::kNone) {
    tr.lm_obs.clear();
    tr.lm_views.clear();
    for (int v = 0; v < V; ++v) {
      const View& view = views[v];
      if (view.rejected || view.valid_idx.empty()) continue;
      LmView lv;
      lv.R = view.R;
      lv.t = view.t;
      lv.identity = view.R == Matrix3d::Identity();
      lv.K[0] = view.K(0, 0);
      lv.K[1] = view.K(0, 1);
      lv.K[2] = view.K(0, 2);
      lv.K[3] = view.K(1, 1);
      lv.K[4] = view.K(1, 2);
      lv.begin = static_cast<int>(tr.lm_obs.size());
      for (size_t j = 0; j < view.valid_idx.size(); ++j) {
        LmObs ob;
        FillPointAndWeight(X, view, j, &ob);
        tr.lm_obs.push_back(ob);
      }
      lv.end = static_cast<int>(tr.lm_obs.size());
      tr.lm_views.push_back(lv);
    }
    const PoseResiduals f{tr.lm_obs.data(), tr.lm_views.data(), static_cast<int>(tr.lm_views.size()),
                          static_cast<int>(tr.lm_obs.size())};
    // TinySolver does not check its start: a start that cannot be evaluated is reported here.
    tr.lm_residuals.resize(f.NumResiduals());
    if (!f(pose, tr.lm_residuals.data(), nullptr)) {
      res.cost = std::numeric_limits<double>::quiet_NaN();
      res.iterations = 0;
    } else {
      PoseSolver& solver = tr.pose_solver;
      // Its loop runs from iteration 1 while iteration < max_num_iterations: + 1 allows
      // max_iterations LM steps, as Ceres' max_num_iterations does on the robust path.
      solver.options.max_num_iterations = o.max_iterations + 1;
      solver.options.gradient_tolerance = kTinyGradientTolerance;
      solver.options.parameter_tolerance = kTinyParameterTolerance;
      solver.options.function_tolerance = kTinyFunctionTolerance;
      Eigen::Map<PoseSolver::Parameters> x(pose);
      PoseSolver::Parameters xv = x;
      const PoseSolver::Summary& summary = solver.Solve(f, &xv);
      x = xv;
      res.cost = summary.final_cost;
      // LM steps tried, accepted or not; at the limit TinySolver's counter has run one past.
      res.iterations = summary.status == PoseSolver::HIT_MAX_ITERATIONS ? summary.iterations - 1 : summary.iterations;
      minimizer_converged = summary.status != PoseSolver::HIT_MAX_ITERATIONS;
    }
  } else {
    // Robust loss: a ceres::Problem with one residual block (and loss) per usable (view, keypoint).
    ceres::Problem::Options popts;
    popts.cost_function_ownership = ceres::DO_NOT_TAKE_OWNERSHIP;
    popts.loss_function_ownership = ceres::DO_NOT_TAKE_OWNERSHIP;
    popts.disable_all_safety_checks = true;
    popts.context = tr.context.get();
    ceres::Problem problem(popts);
    std::unique_ptr<ceres::LossFunction> loss;
    if (o.loss == Loss::kHuber) loss.reset(new ceres::HuberLoss(o.loss_scale));
    if (o.loss == Loss::kCauchy) loss.reset(new ceres::CauchyLoss(o.loss_scale));
    size_t k = 0;
    for (int v = 0; v < V; ++v) {
      const View& view = views[v];
      if (view.rejected) continue;
      const bool identity = view.R == Matrix3d::Identity() && view.t.isZero(0.0);
      for (size_t j = 0; j < view.valid_idx.size(); ++j) {
        Slot* s = tr.Get(k++);
        Observation& ob = s->obs;
        FillPointAndWeight(X, view, j, &ob);
        for (int r = 0; r < 3; ++r) {
          for (int c = 0; c < 3; ++c) ob.Rv[3 * r + c] = view.R(r, c);
          ob.tv[r] = view.t(r);
        }
        ob.K[0] = view.K(0, 0);
        ob.K[1] = view.K(0, 1);
        ob.K[2] = view.K(0, 2);
        ob.K[3] = view.K(1, 1);
        ob.K[4] = view.K(1, 2);
        ob.identity_view = identity;
        problem.AddResidualBlock(&s->cost, loss.get(), pose, pose + 3);
      }
    }
    ceres::Solver::Options so;
    so.linear_solver_type = ceres::DENSE_NORMAL_CHOLESKY;
    so.dense_linear_algebra_library_type = ceres::EIGEN;
    so.num_threads = 1;
    so.max_num_iterations = o.max_iterations;
    so.function_tolerance = 1e-10;
    so.parameter_tolerance = 1e-10;
    so.gradient_tolerance = 1e-12;
    so.logging_type = ceres::SILENT;
    so.minimizer_progress_to_stdout = false;
    ceres::Solver::Summary summary;
    ceres::Solve(so, &problem, &summary);
    // Ceres reports -1 when the start cannot be evaluated (a point behind its camera): NaN, as above.
    res.cost = summary.final_cost < 0.0 ? std::numeric_limits<double>::quiet_NaN() : summary.final_cost;
    res.iterations = summary.num_successful_steps + summary.num_unsuccessful_steps;
    minimizer_converged = summary.termination_type == ceres::CONVERGENCE;
  }

  ceres::AngleAxisToRotationMatrix(pose, res.R.data());
  res.t = Vector3d(pose[3], pose[4], pose[5]);
  bool in_front = true;
  res.rms_px.assign(V, std::numeric_limits<double>::quiet_NaN());
  res.views_used.assign(V, 0);
  for (int v = 0; v < V; ++v) {
    const View& view = views[v];
    res.views_used[v] = !view.rejected && !view.valid_idx.empty();
    double se = 0.0;
    for (int i : view.valid_idx) {
      const Vector3d q = view.R * (res.R * Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]) + res.t) + view.t;
      if (!(q(2) > kMinDepth) && res.views_used[v]) in_front = false;
      const Vector3d h = view.K * (q / q(2));
      se += (h.head<2>() - Vector2d(view.points[2 * i], view.points[2 * i + 1])).squaredNorm();
    }
    if (!view.valid_idx.empty()) res.rms_px[v] = std::sqrt(se / view.valid_idx.size());
  }
  res.converged = minimizer_converged && in_front && res.R.allFinite() &&
                  res.t.allFinite() && std::isfinite(res.cost);
  return res;
}

void SolveBatch(const std::vector<BatchProblem>& problems, int n, const Options& options, int n_threads,
                std::vector<Result>* results, std::vector<std::string>* errors) {
  const size_t B = problems.size();
  results->assign(B, Result());
  errors->assign(B, std::string());
  if (B == 0) return;
  if (n_threads <= 0) n_threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  n_threads = static_cast<int>(std::min<size_t>(n_threads, B));
  // Static split into contiguous chunks: every thread writes only its own rows, nothing is shared
  // (solves cost about the same, so dynamic scheduling buys nothing).
  auto work = [&](int part) {
    const size_t begin = B * part / n_threads, end = B * (part + 1) / n_threads;
    for (size_t b = begin; b < end; ++b) {
      try {
        const BatchProblem& pb = problems[b];
        if (pb.initial_pose != nullptr) {
          Options ob = options;
          if (!AllFinite(pb.initial_pose, 16)) Fail("initial_pose", "must be finite");
          const Matrix4d T = Eigen::Map<const RowMat4>(pb.initial_pose);
          ob.has_initial_pose = true;
          ob.initial_R = T.topLeftCorner<3, 3>();
          ob.initial_t = T.topRightCorner<3, 1>();
          (*results)[b] = Solve(pb.object_points, n, pb.views, ob);
        } else {
          (*results)[b] = Solve(pb.object_points, n, pb.views, options);
        }
      } catch (const std::exception& e) {
        (*errors)[b] = e.what();
      }
    }
  };
  std::vector<std::thread> pool;
  pool.reserve(n_threads - 1);
  for (int i = 1; i < n_threads; ++i) pool.emplace_back(work, i);
  work(0);
  for (auto& th : pool) th.join();
}

}  // namespace mvpnp
