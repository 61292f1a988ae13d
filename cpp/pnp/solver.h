// mvpnp::Solve in stages: select and reject views, initialise, minimise (ceres::TinySolver, the
// robust loss folded into the residuals), finish (pose, per-view errors, convergence).
#pragma once

#include <vector>

#include "pnp/validate.h"

namespace mvpnp {
namespace detail {

// Validates the views and rejects the worst one when its score > reject_ratio * the best view's
// (thesis 3.1.1). Throws when fewer than 4 observations remain.
std::vector<View> SelectViews(const double* X, int n, const std::vector<ViewData>& data, bool has_cov,
                              const Options& o);

// What a minimiser reports. cost is NaN when the start cannot be evaluated.
struct Minimum {
  double cost = 0.0;
  int iterations = 0;
  bool converged = false;  // stopped on a convergence test, not on the iteration limit
};

// Minimises 0.5 sum rho(|W r|^2) over pose = (angle-axis, t), in place, from its current value.
Minimum Minimise(const double* X, const std::vector<View>& views, const Options& o, double pose[6]);

// The result: pose from the parameters, per-view RMS and scores, views used, convergence, and the
// pose covariance (see Result::cov).
Result Finish(const double* X, const std::vector<View>& views, bool has_cov, const Options& o,
              const double pose[6], const Minimum& m);

// Result::cov at pose (R, t) over the used views' valid keypoints; false (cov untouched) when the
// information matrix is rank-deficient. whitened: the weights whiten the keypoint covariances
// (Mahalanobis weighting), so the covariance is the inverse information matrix.
bool PoseCovariance(const double* X, const std::vector<View>& views, const Matrix3d& R, const Vector3d& t,
                    bool whitened, Eigen::Matrix<double, 6, 6>* cov);

}  // namespace detail
}  // namespace mvpnp
