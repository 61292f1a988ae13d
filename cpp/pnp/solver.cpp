#include "pnp/solver.h"

#include <ceres/rotation.h>
#include <ceres/tiny_solver.h>

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "pnp/init.h"
#include "pnp/residuals.h"

namespace mvpnp {

int version() { return 2; }

namespace detail {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
// The pose covariance is NaN when the Jacobi-scaled information matrix has an eigenvalue below this
// fraction of its largest (1e-12: the float64 inverse would keep few correct digits).
constexpr double kCovRankTolerance = 1e-12;

using PoseSolver = ceres::TinySolver<PoseResiduals>;

// Per-thread buffers, reused across solves.
struct ThreadResources {
  std::vector<LmObs> lm_obs;
  std::vector<LmView> lm_views;
  std::vector<double> lm_residuals;
  PoseSolver pose_solver;  // keeps its buffers between solves of the same size
};

ThreadResources& Resources() {
  thread_local ThreadResources r;
  return r;
}

}  // namespace

std::vector<View> SelectViews(const double* X, int n, const std::vector<ViewData>& data, bool has_cov,
                              const Options& o) {
  const int V = static_cast<int>(data.size());
  std::vector<View> views;
  views.reserve(V);
  for (int v = 0; v < V; ++v) views.push_back(MakeView(data[v], v, n, has_cov, o));

  // The best view is the one the initialisation solves alone, so only a view with >= 4 usable
  // keypoints can be it; otherwise rejection could leave fewer than 4 observations.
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
  // Keypoints that coincide or lie on one line in every view show the object as a point or a line: like
  // coincident or collinear object points, they leave the pose undetermined.
  bool determined = false;
  for (const View& view : views) determined = determined || (!view.rejected && !Degenerate(view));
  if (!determined)
    Fail(AllPointsName(o.naming), "the keypoints coincide (spread below " + Num(kMinSpreadPx) +
                                      " px) or lie on one line in every view; the pose is not determined");
  return views;
}

Minimum Minimise(const double* X, const std::vector<View>& views, const Options& o, double pose[6]) {
  ThreadResources& tr = Resources();
  tr.lm_obs.clear();
  tr.lm_views.clear();
  for (const View& view : views) {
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
                        static_cast<int>(tr.lm_obs.size()), RobustLoss{o.loss, o.loss_scale}};
  Minimum m;
  // TinySolver does not check its start: a start that cannot be evaluated is reported here.
  tr.lm_residuals.resize(f.NumResiduals());
  if (!f(pose, tr.lm_residuals.data(), nullptr)) {
    m.cost = kNaN;
    return m;
  }
  PoseSolver& solver = tr.pose_solver;
  // Its loop runs from iteration 1 while iteration < max_num_iterations: + 1 allows
  // max_iterations LM steps.
  solver.options.max_num_iterations = o.max_iterations + 1;
  solver.options.gradient_tolerance = kTinyGradientTolerance;
  solver.options.parameter_tolerance = kTinyParameterTolerance;
  solver.options.function_tolerance = kTinyFunctionTolerance;
  Eigen::Map<PoseSolver::Parameters> x(pose);
  PoseSolver::Parameters xv = x;
  const PoseSolver::Summary& summary = solver.Solve(f, &xv);
  x = xv;
  m.cost = summary.final_cost;
  // LM steps tried, accepted or not; at the limit TinySolver's counter has run one past.
  m.iterations = summary.status == PoseSolver::HIT_MAX_ITERATIONS ? summary.iterations - 1 : summary.iterations;
  m.converged = summary.status != PoseSolver::HIT_MAX_ITERATIONS;
  return m;
}

bool PoseCovariance(const double* X, const std::vector<View>& views, const Matrix3d& R, const Vector3d& t,
                    bool whitened, Eigen::Matrix<double, 6, 6>* cov) {
  // whitened: W_k Sigma_k W_k^T = I for every observation (Mahalanobis weighting), so the sandwich
  // H^-1 M H^-1 is H^-1 and M is not accumulated.
  using Mat6 = Eigen::Matrix<double, 6, 6>;
  using Mat26 = Eigen::Matrix<double, 2, 6>;
  Mat6 H = Mat6::Zero(), M = Mat6::Zero();
  for (const View& view : views) {
    if (view.rejected || view.valid_idx.empty() || view.cov == nullptr) continue;
    for (size_t j = 0; j < view.valid_idx.size(); ++j) {
      const int i = view.valid_idx[j];
      const Vector3d p = R * Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]);
      const Vector3d q = view.R * (p + t) + view.t;
      const double iz = 1.0 / q(2), xn = q(0) * iz, yn = q(1) * iz;
      const Matrix3d& K = view.K;
      Eigen::Matrix<double, 2, 3> D;  // d pi(K q) / dq
      D << K(0, 0) * iz, K(0, 1) * iz, -(K(0, 0) * xn + K(0, 1) * yn) * iz, 0.0, K(1, 1) * iz, -K(1, 1) * yn * iz;
      // q(e) = R_v (exp([dtheta]) R X + t + dt) + t_v: dq/ddtheta = -R_v [R X]x, dq/ddt = R_v.
      Matrix3d px;
      px << 0.0, -p(2), p(1), p(2), 0.0, -p(0), -p(1), p(0), 0.0;
      Mat26 J;
      J.leftCols<3>() = -D * view.R * px;
      J.rightCols<3>() = D * view.R;
      J = view.W[j] * J;
      H.noalias() += J.transpose() * J;
      if (whitened) continue;
      const double* c = view.cov + 4 * i;
      Eigen::Matrix2d S;
      S << c[0], 0.5 * (c[1] + c[2]), 0.5 * (c[1] + c[2]), c[3];
      const Eigen::Matrix2d WS = view.W[j] * S * view.W[j].transpose();  // covariance of the weighted residual
      M.noalias() += J.transpose() * WS * J;
    }
  }
  // Jacobi scaling first: rotation (rad) and translation (m) columns differ by orders of magnitude.
  const Eigen::Matrix<double, 6, 1> d = H.diagonal();
  if (!H.allFinite() || !(d.minCoeff() > 0.0)) return false;
  const Eigen::Matrix<double, 6, 1> s = d.cwiseSqrt().cwiseInverse();
  const Mat6 Hs = s.asDiagonal() * H * s.asDiagonal();
  const Eigen::SelfAdjointEigenSolver<Mat6> es(Hs);
  if (es.info() != Eigen::Success) return false;
  const Eigen::Matrix<double, 6, 1> ev = es.eigenvalues();
  if (!(ev(0) > kCovRankTolerance * ev(5))) return false;
  const Mat6 Hinv = s.asDiagonal() * es.eigenvectors() * ev.cwiseInverse().asDiagonal() *
                    es.eigenvectors().transpose() * s.asDiagonal();
  Mat6 C = whitened ? Hinv : Mat6(Hinv * M * Hinv);
  C = 0.5 * (C + C.transpose());
  if (!C.allFinite()) return false;
  *cov = C;
  return true;
}

Result Finish(const double* X, const std::vector<View>& views, bool has_cov, const Options& o,
              const double pose[6], const Minimum& m) {
  Result res;
  const int V = static_cast<int>(views.size());
  ceres::AngleAxisToRotationMatrix(pose, res.R.data());
  res.t = Vector3d(pose[3], pose[4], pose[5]);
  res.cost = m.cost;
  res.iterations = m.iterations;
  bool in_front = true;
  double spread = 0.0;  // the widest spread of the keypoints projected by the result, over the used views
  res.rms_px.assign(V, kNaN);
  res.views_used.assign(V, 0);
  res.view_scores.assign(V, kNaN);
  for (int v = 0; v < V; ++v) {
    const View& view = views[v];
    res.views_used[v] = !view.rejected && !view.valid_idx.empty();
    if (has_cov) res.view_scores[v] = view.score;
    double se = 0.0, sum_sq = 0.0;
    Vector2d first = Vector2d::Zero(), sum = Vector2d::Zero();
    for (int i : view.valid_idx) {
      const Vector3d q = view.R * (res.R * Vector3d(X[3 * i], X[3 * i + 1], X[3 * i + 2]) + res.t) + view.t;
      if (!(q(2) > kMinDepth) && res.views_used[v]) in_front = false;
      const Vector2d h = (view.K * (q / q(2))).head<2>();
      se += (h - Vector2d(view.points[2 * i], view.points[2 * i + 1])).squaredNorm();
      if (i == view.valid_idx[0]) first = h;
      sum += h - first;
      sum_sq += (h - first).squaredNorm();
    }
    if (!view.valid_idx.empty()) res.rms_px[v] = std::sqrt(se / view.valid_idx.size());
    if (res.views_used[v]) spread = std::max(spread, Spread(static_cast<int>(view.valid_idx.size()), sum, sum_sq));
  }
  // A pose so far away that the keypoints project onto one point is where the minimiser stalls (its
  // gradient vanishes), not a fit: never converged.
  res.converged = m.converged && in_front && spread >= kMinSpreadPx && res.R.allFinite() && res.t.allFinite() &&
                  std::isfinite(res.cost);
  if (has_cov && o.loss == Loss::kNone && res.converged)
    PoseCovariance(X, views, res.R, res.t, o.weighting == Weighting::kMahalanobis, &res.cov);
  return res;
}

}  // namespace detail

Result Solve(const double* X, int n, const std::vector<ViewData>& data, const Options& o) {
  using namespace detail;
  CheckOptions(o);
  if (data.empty()) Fail(AllPointsName(o.naming), "at least one view is needed");
  CheckObjectPoints(X, n);
  const bool has_cov = data[0].cov != nullptr;
  const std::vector<View> views = SelectViews(X, n, data, has_cov, o);

  Matrix3d R0;
  Vector3d t0;
  const std::string init = Initialise(X, n, views, data, has_cov, o, &R0, &t0);

  double pose[6];
  ceres::RotationMatrixToAngleAxis(R0.data(), pose);  // Eigen storage is column-major, as Ceres expects
  pose[3] = t0(0);
  pose[4] = t0(1);
  pose[5] = t0(2);
  const Minimum m = Minimise(X, views, o, pose);

  Result res = Finish(X, views, has_cov, o, pose, m);
  res.init = init;
  return res;
}

}  // namespace mvpnp
