// The two residuals of the pose (angle-axis aa, translation t in the reference frame): the
// templated one for ceres::Problem (robust loss) and the analytic one for ceres::TinySolver.
// Both compute r = W (pi(K_v (R_v (R(aa) X + t) + t_v)) - uv) for one (view, keypoint).
#pragma once

#include <ceres/jet.h>
#include <ceres/rotation.h>

#include <Eigen/Core>
#include <algorithm>
#include <limits>

#include "validate.h"

namespace mvpnp {
namespace detail {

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

// TinySolver's stopping tests (values as on the robust path): max |J_s^T f| with the Jacobi-scaled
// Jacobian J_s; |dx| <= tol * (|x| + tol); and |2 * cost change| < tol, which unlike Ceres'
// function_tolerance is absolute (squared weighted px). Its default 1e-6 for the latter stops
// noise-free solves at costs ~1e-12 and ~2e-7 deg of rotation; the function test is the one that ends
// most solves, so 1e-10 costs about 0.5 us per solve over 1e-8 and buys margin for small costs.
constexpr double kTinyGradientTolerance = 1e-10;
constexpr double kTinyParameterTolerance = 1e-10;
constexpr double kTinyFunctionTolerance = 1e-10;

}  // namespace detail
}  // namespace mvpnp
