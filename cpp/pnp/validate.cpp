#include "pnp/validate.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <sstream>
#include <utility>

namespace mvpnp {

std::string ArgName(Naming naming, ViewArg arg, int v) {
  static const char* base[] = {"points", "cov", "valid", "K", "T_cam_ref"};
  const std::string b = base[static_cast<int>(arg)];
  switch (naming) {
    case Naming::kMono:
      return b;
    case Naming::kStereo:
      if (arg == ViewArg::kK) return "K";
      if (arg == ViewArg::kT) return "baseline";
      return (v == 0 ? "left_" : "right_") + b;
    case Naming::kMulti:
    default:
      return b + "[" + std::to_string(v) + "]";
  }
}

namespace detail {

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

bool IsRotation(const Matrix3d& R, double tol) {
  return R.allFinite() && (R.transpose() * R - Matrix3d::Identity()).cwiseAbs().maxCoeff() <= tol &&
         R.determinant() > 0.0;
}

void CheckOptions(const Options& o) {
  if (static_cast<int>(o.weighting) < 0 || static_cast<int>(o.weighting) > 2)
    Fail("weighting", "unknown value");
  if (static_cast<int>(o.init) < 0 || static_cast<int>(o.init) > 4) Fail("init", "unknown value");
  if (static_cast<int>(o.loss) < 0 || static_cast<int>(o.loss) > 2) Fail("loss", "unknown value");
  if (!(o.reject_ratio >= 1.0)) Fail("reject_ratio", "must be >= 1 (inf disables), got " + Num(o.reject_ratio));
  if (!(o.loss_scale > 0.0) || !std::isfinite(o.loss_scale))
    Fail("loss_scale_px", "must be finite and > 0, got " + Num(o.loss_scale));
  if (o.max_iterations < 1 || o.max_iterations > kMaxIterations)
    Fail("max_iterations", "must be 1.." + std::to_string(kMaxIterations) + ", got " + std::to_string(o.max_iterations));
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
  if (d.K == nullptr) Fail(ArgName(nm, ViewArg::kK, v), "missing");
  if (d.T_cam_ref == nullptr) Fail(ArgName(nm, ViewArg::kT, v), "missing");
  if (d.points == nullptr) Fail(ArgName(nm, ViewArg::kPoints, v), "missing");
  if (has_cov != (d.cov != nullptr))
    Fail(ArgName(nm, ViewArg::kCov, v), "covariances must be given for every view or for none");
  // Names are built only on failure (they cost a heap allocation each).
  const auto kname = [&] { return ArgName(nm, ViewArg::kK, v); };
  if (!AllFinite(d.K, 9)) Fail(kname(), "must be finite");
  view.K = Eigen::Map<const RowMat3>(d.K);
  if (view.K(2, 0) != 0.0 || view.K(2, 1) != 0.0 || view.K(2, 2) != 1.0 || view.K(1, 0) != 0.0)
    Fail(kname(), "must be upper triangular with last row (0, 0, 1)");
  if (!(view.K(0, 0) > 0.0) || !(view.K(1, 1) > 0.0)) Fail(kname(), "focal lengths must be > 0");
  const auto tname = [&] { return ArgName(nm, ViewArg::kT, v); };
  if (!AllFinite(d.T_cam_ref, 16)) Fail(tname(), "must be finite");
  const Matrix4d T = Eigen::Map<const RowMat4>(d.T_cam_ref);
  if ((T.row(3) - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() > 1e-9)
    Fail(tname(), "last row must be (0, 0, 0, 1)");
  view.R = T.topLeftCorner<3, 3>();
  view.t = T.topRightCorner<3, 1>();
  if (!IsRotation(view.R)) Fail(tname(), "rotation part must be orthonormal with det +1");

  view.points = d.points;
  view.cov = d.cov;
  const auto pname = [&] { return ArgName(nm, ViewArg::kPoints, v); };
  const auto cname = [&] { return ArgName(nm, ViewArg::kCov, v); };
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

double Spread(int n, const Vector2d& sum, double sum_sq) {
  return n > 0 ? std::sqrt(std::max(sum_sq / n - (sum / n).squaredNorm(), 0.0)) : 0.0;
}

bool Degenerate(const View& view) {
  const int n = static_cast<int>(view.valid_idx.size());
  if (n < 3) return true;
  const int i0 = view.valid_idx[0];
  const Vector2d p0(view.points[2 * i0], view.points[2 * i0 + 1]);
  Vector2d sum = Vector2d::Zero();
  double sum_sq = 0.0;
  for (int i : view.valid_idx) {
    const Vector2d d = Vector2d(view.points[2 * i], view.points[2 * i + 1]) - p0;
    sum += d;
    sum_sq += d.squaredNorm();
  }
  if (Spread(n, sum, sum_sq) < kMinSpreadPx) return true;
  // on one line: the smaller principal variance vanishes next to the larger (1e-12: a line's rounding)
  const Vector2d m = sum / n;
  Eigen::Matrix2d S = Eigen::Matrix2d::Zero();
  for (int i : view.valid_idx) {
    const Vector2d d = Vector2d(view.points[2 * i], view.points[2 * i + 1]) - p0 - m;
    S += d * d.transpose();
  }
  const Vector2d ev = Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d>(S, Eigen::EigenvaluesOnly).eigenvalues();
  return !(ev(0) > 1e-12 * ev(1));
}

void CheckObjectPoints(const double* X, int n) {
  if (X == nullptr) Fail("object_points", "missing");
  if (n < 4) Fail("object_points", "at least 4 keypoints are needed, got " + std::to_string(n));
  if (!AllFinite(X, 3 * n)) Fail("object_points", "must be finite");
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

}  // namespace detail

namespace {
template <class E, size_t N>
E Parse(const EnumName<E> (&table)[N], const std::string& name, const char* arg) {
  for (const auto& e : table)
    if (name == e.name) return e.value;
  std::string all;
  for (const auto& e : table) all += std::string(all.empty() ? "" : ", ") + "'" + e.name + "'";
  detail::Fail(arg, "expected one of (" + all + "), got '" + name + "'");
}
}  // namespace

Weighting ParseWeighting(const std::string& name) { return Parse(kWeightingNames, name, "weighting"); }
Init ParseInit(const std::string& name) { return Parse(kInitNames, name, "init"); }
Loss ParseLoss(const std::string& name) { return Parse(kLossNames, name, "loss"); }

}  // namespace mvpnp
