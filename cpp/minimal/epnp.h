// EPnP (Lepetit et al. 2009) on one view, following OpenCV's epnp.cpp so that results agree with
// cv2.SOLVEPNP_EPNP. Unreliable with exactly 4 points: see P3PFour.
#pragma once

#include <Eigen/Core>

#include <vector>

namespace mvpnp {
namespace detail {

// EPnP on the keypoints idx (>= 4) of X (n, 3) / uv (n, 2) px. False when degenerate; otherwise
// (R, t) maps model -> camera.
bool EpnpIndexed(const double* X, const double* uv, const std::vector<int>& idx, const Eigen::Matrix3d& K,
                 Eigen::Matrix3d* R, Eigen::Vector3d* t);

}  // namespace detail
}  // namespace mvpnp
