#include "pnp/init.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <numeric>

#include "minimal/epnp.h"
#include "minimal/kabsch.h"
#include "minimal/p3p.h"

namespace mvpnp {
namespace detail {

void CameraToReference(const View& view, const Matrix3d& Rc, const Vector3d& tc, Matrix3d* R, Vector3d* t) {
  *R = view.R.transpose() * Rc;
  *t = view.R.transpose() * (tc - view.t);
}

double WeightedCost(const double* X, const std::vector<View>& views, const Matrix3d& R, const Vector3d& t,
                    double bound) {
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


namespace {

// Best view with >= 4 usable keypoints: lowest score with covariances, else the most keypoints; -1
// when there is none.
int BestView(const std::vector<View>& views, bool has_cov) {
  int iv = -1;
  for (int v = 0; v < static_cast<int>(views.size()); ++v) {
    const View& view = views[v];
    if (view.rejected || view.valid_idx.size() < 4) continue;
    if (iv < 0 || (has_cov ? view.score < views[iv].score : view.valid_idx.size() > views[iv].valid_idx.size())) iv = v;
  }
  return iv;
}

// P3P on the 4 lowest-variance keypoints of the view; the candidate with the lowest weighted cost
// over every usable observation wins (disambiguation that also uses the other keypoints). False
// when no candidate has a finite cost.
bool LowestVarianceInit(const double* X, const std::vector<View>& views, const View& view, Matrix3d* Rc,
                        Vector3d* tc) {
  std::vector<int> order(view.valid_idx.size());
  std::iota(order.begin(), order.end(), 0);
  std::partial_sort(order.begin(), order.begin() + 4, order.end(),
                    [&](int a, int b) { return view.trace[a] < view.trace[b]; });
  int idx[4];
  for (int k = 0; k < 4; ++k) idx[k] = view.valid_idx[order[k]];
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
      *Rc = Rs[c];
      *tc = ts[c];
    }
  }
  return std::isfinite(best_cost);
}

}  // namespace

std::string Initialise(const double* X, int n, const std::vector<View>& views, const std::vector<ViewData>& data,
                       bool has_cov, const Options& o, Matrix3d* R0, Vector3d* t0) {
  Init init = o.init;
  if (init == Init::kAuto) init = o.has_initial_pose ? Init::kGiven : (has_cov ? Init::kLowestVariance : Init::kEpnp);
  if (init == Init::kLowestVariance && !has_cov) Fail("init", "'lowest_variance' needs covariances");
  if (init == Init::kGiven) {
    *R0 = o.initial_R;
    *t0 = o.initial_t;
    return "given";
  }
  if (init == Init::kTriangulate) {
    TriangulateInit(X, n, views, data, R0, t0);
    return "triangulate";
  }
  const int iv = BestView(views, has_cov);
  const std::string which = init == Init::kEpnp ? "epnp" : "lowest_variance";
  if (iv < 0) Fail(AllPointsName(o.naming), "no view has 4 usable keypoints, needed by init='" + which + "'");
  const View& view = views[iv];
  Matrix3d Rc;
  Vector3d tc;
  std::string ran;
  bool ok = false;
  if (init == Init::kLowestVariance) {
    ok = LowestVarianceInit(X, views, view, &Rc, &tc);
    ran = "lowest_variance";
  }
  if (!ok) {  // EPnP on all of the view's keypoints (also the fallback for a degenerate 4-point set)
    ok = EpnpIndexed(X, view.points, view.valid_idx, view.K, &Rc, &tc);
    ran = "epnp";
  }
  if (!ok) Fail("object_points", "degenerate keypoint configuration: EPnP failed");
  CameraToReference(view, Rc, tc, R0, t0);
  return ran;
}

}  // namespace detail
}  // namespace mvpnp
