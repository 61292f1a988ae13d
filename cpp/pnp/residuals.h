// The residuals of the pose (angle-axis aa, translation t in the reference frame) for
// ceres::TinySolver: r = W (pi(K_v (R_v (R(aa) X + t) + t_v)) - uv) per (view, keypoint), with an
// analytic Jacobian, and the robust loss folded into both.
#pragma once

#include <ceres/jet.h>
#include <ceres/rotation.h>

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <limits>

#include "pnp/validate.h"

namespace mvpnp {
namespace detail {

// The problem is a 6-parameter least-squares problem. Building a ceres::Problem for it costs more
// than solving it, so it is minimised by ceres::TinySolver, Ceres' dense Levenberg-Marquardt for
// small problems (Jacobi scaling, 6x6 normal equations by LDLT; its buffers, kept per thread, are
// reallocated only when the number of residuals changes), with the analytic Jacobian below.
//
// A robust loss rho(s), s = |r|^2, enters as the residual r' = f(s) r with f = sqrt(rho(s) / s):
// then 0.5 |r'|^2 = 0.5 rho(s) exactly, so TinySolver's cost, step acceptance and stopping tests
// see the robust objective itself, and its exact Jacobian J' = f J + 2 f'(s) r (r^T J) makes LM a
// Gauss-Newton method on it (Ceres' Corrector instead rescales r and J so that only the gradient
// matches, which needs a solver that evaluates rho separately).
struct RobustLoss {
  Loss kind = Loss::kNone;
  double scale = 1.0;  // c: Huber rho = s (s <= c^2), 2 c sqrt(s) - c^2; Cauchy rho = c^2 log(1 + s / c^2)

  // f(s) and f'(s); false where f = 1, f' = 0 (no change).
  bool Factor(double s, double* f, double* df) const {
    const double c2 = scale * scale;
    if (kind == Loss::kHuber) {
      if (s <= c2) return false;
      const double is = 1.0 / s, irs = std::sqrt(is);  // 1 / s, 1 / sqrt(s)
      const double g = 2.0 * scale * irs - c2 * is;   // f^2
      *f = std::sqrt(g);
      *df = (c2 * is * is - scale * irs * is) / (2.0 * *f);
      return true;
    }
    if (kind == Loss::kCauchy) {
      const double u = s / c2;
      double g, dg;  // g(u) = log1p(u) / u = f^2, and g'(u)
      if (u < 1e-4) {  // series: the closed forms cancel catastrophically near 0
        g = 1.0 + u * (-0.5 + u * (1.0 / 3.0 - 0.25 * u));
        dg = -0.5 + u * (2.0 / 3.0 - 0.75 * u);
      } else {
        const double l = std::log1p(u);
        g = l / u;
        dg = (u / (1.0 + u) - l) / (u * u);
      }
      *f = std::sqrt(g);
      *df = dg / (2.0 * *f * c2);
      return true;
    }
    return false;
  }

  // r (2) -> f r; J (2 rows of 6, column stride m, or null) -> f J + 2 f' r (r^T J).
  void Apply(double* r, double* J, int m) const {
    double f, df;
    if (!Factor(r[0] * r[0] + r[1] * r[1], &f, &df)) return;
    if (J != nullptr) {
      const double a0 = 2.0 * df * r[0], a1 = 2.0 * df * r[1];
      for (int j = 0; j < 6; ++j) {
        double* c = J + j * m;
        const double rJ = r[0] * c[0] + r[1] * c[1];
        c[0] = f * c[0] + a0 * rJ;
        c[1] = f * c[1] + a1 * rJ;
      }
    }
    r[0] *= f;
    r[1] *= f;
  }
};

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

// TinySolver functor: residual 2k, 2k+1 = W_k r_k of observation k (robustified by loss);
// jacobian column-major (2n x 6).
struct PoseResiduals {
  using Scalar = double;
  enum { NUM_RESIDUALS = Eigen::Dynamic, NUM_PARAMETERS = 6 };
  const LmObs* obs;
  const LmView* views;
  int n_views;
  int n_obs;
  RobustLoss loss;

  int NumResiduals() const { return 2 * n_obs; }

  // False when a point is not in front of its camera. TinySolver ignores the return value of a
  // trial step's evaluation, so the residuals are then NaN: the step's cost change is NaN and
  // TinySolver rejects it.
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
    const bool robust = loss.kind != Loss::kNone;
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
        if (jacobian == nullptr) {
          if (robust) loss.Apply(residuals + 2 * k, nullptr, m);
          continue;
        }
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
        if (robust) loss.Apply(residuals + 2 * k, jacobian + 2 * k, m);
      }
    }
    return true;
  }
};

// TinySolver's stopping tests: max |J_s^T f| with the Jacobi-scaled
// Jacobian J_s; |dx| <= tol * (|x| + tol); and |2 * cost change| < tol, which unlike Ceres'
// function_tolerance is absolute (squared weighted px). Its default 1e-6 for the latter stops
// noise-free solves at costs ~1e-12 and ~2e-7 deg of rotation; the function test is the one that ends
// most solves, so 1e-10 costs about 0.5 us per solve over 1e-8 and buys margin for small costs.
constexpr double kTinyGradientTolerance = 1e-10;
constexpr double kTinyParameterTolerance = 1e-10;
constexpr double kTinyFunctionTolerance = 1e-10;

}  // namespace detail
}  // namespace mvpnp
