// P3P (Grunert's quartic, as in Haralick et al. 1994) and the 4-point PnP built on it.
#pragma once

#include <Eigen/Core>

namespace mvpnp {
namespace detail {

// Real roots of a[0] x^4 + a[1] x^3 + a[2] x^2 + a[3] x + a[4] (a[0] != 0): Ferrari's closed form,
// then Newton polish; nearly-real pairs are kept as real (noise makes true roots complex). A root
// of multiplicity m is found to about eps^(1/m) and may come back up to m times. Returns their
// number (0 when a[0] is negligible).
int QuarticRoots(const double a[5], double roots[4]);

// Up to 4 poses (model -> camera) from 3 model points and their unit bearing vectors.
int P3P(const Eigen::Vector3d P[3], const Eigen::Vector3d f[3], Eigen::Matrix3d Rs[4], Eigen::Vector3d ts[4]);

// P3P on each triple of the keypoints idx[0..3] of X (n, 3) / uv (n, 2) px: up to 16 candidate poses.
int P3PCandidates(const double* X, const double* uv, const int idx[4], const Eigen::Matrix3d& K,
                  Eigen::Matrix3d Rs[16], Eigen::Vector3d ts[16]);

// The candidate with the lowest reprojection error on all 4 points (disambiguation by the fourth).
bool P3PFour(const double* X, const double* uv, const int idx[4], const Eigen::Matrix3d& K, Eigen::Matrix3d* R,
             Eigen::Vector3d* t);

}  // namespace detail
}  // namespace mvpnp
