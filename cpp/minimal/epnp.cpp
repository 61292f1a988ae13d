#include "minimal/epnp.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>

#include "minimal/kabsch.h"
#include "minimal/minimal.h"

namespace mvpnp {
namespace detail {
namespace {

using Eigen::Matrix3d;
using Eigen::Vector2d;
using Eigen::Vector3d;

constexpr double kInf = std::numeric_limits<double>::infinity();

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
    RefitTranslation(*R, t);
    double err = 0.0;
    for (int i = 0; i < n; ++i) {
      const Vector3d q = *R * pws[i] + *t;
      const double ue = fu * q(0) / q(2), ve = fv * q(1) / q(2);
      err += std::hypot(us[i](0) - ue, us[i](1) - ve);
    }
    return err / n;
  }

  // t given R by linear least squares on the projection equations (x_n (R p + t)_z = (R p + t)_x,
  // same for y). Kabsch's t inherits any error in the scale of the betas, which planar scenes (a
  // degenerate control point, a larger null space of M) produce while R stays exact.
  void RefitTranslation(const Matrix3d& R, Vector3d* t) const {
    Matrix3d AtA = Matrix3d::Zero();
    Vector3d Atb = Vector3d::Zero();
    for (int i = 0; i < n; ++i) {
      const Vector3d q = R * pws[i];
      const double xn = us[i](0) / fu, yn = us[i](1) / fv;
      const Vector3d a0(1.0, 0.0, -xn), a1(0.0, 1.0, -yn);
      AtA.noalias() += a0 * a0.transpose() + a1 * a1.transpose();
      Atb += a0 * (xn * q(2) - q(0)) + a1 * (yn * q(2) - q(1));
    }
    const Eigen::LDLT<Matrix3d> ldlt(AtA);
    const Vector3d tr = ldlt.solve(Atb);
    if (ldlt.info() == Eigen::Success && tr.allFinite() && tr(2) > 0.0) *t = tr;
  }

  // Least squares L x = rho by column-pivoting QR for the 6x3, 6x4 and 6x5 systems alike: one
  // instantiation of the QR (each costs several seconds of compile time) and no heap.
  using Mat6x = Eigen::Matrix<double, 6, Eigen::Dynamic, 0, 6, 5>;
  static Eigen::Matrix<double, Eigen::Dynamic, 1, 0, 5, 1> SolveLeastSquares(const Mat6x& L,
                                                                            const Eigen::Matrix<double, 6, 1>& rho) {
    return Eigen::ColPivHouseholderQR<Mat6x>(L).solve(rho);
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
      if (llt.info() != Eigen::Success || !dx.allFinite()) dx = SolveLeastSquares(A, b);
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
        const Eigen::Vector4d b4 = SolveLeastSquares(L4, rho);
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
          b.head<3>() = SolveLeastSquares(L3, rho);
        } else {
          const Eigen::Matrix<double, 6, 5> L5 = L.leftCols<5>();
          b = SolveLeastSquares(L5, rho);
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

}  // namespace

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

}  // namespace detail

bool Epnp(const double* object_points, const double* points, int n, const Eigen::Matrix3d& K, Eigen::Matrix3d* R,
          Eigen::Vector3d* t) {
  std::vector<int> idx(n);
  std::iota(idx.begin(), idx.end(), 0);
  return detail::EpnpIndexed(object_points, points, idx, K, R, t);
}

}  // namespace mvpnp
