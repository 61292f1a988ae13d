// The public functions of mvpnp_minimal, the classic solvers on Eigen alone. The solver library
// (pnp/mvpnp.h) uses them for its initialisation and passes them on to its own callers.
#pragma once

#include <Eigen/Core>

namespace mvpnp {

// Classic EPnP (Lepetit et al. 2009) on one view. points (n, 2) px, K (3, 3), n >= 4.
// Returns false when the configuration is degenerate; otherwise (R, t) maps model -> camera.
bool Epnp(const double* object_points, const double* points, int n, const Eigen::Matrix3d& K,
          Eigen::Matrix3d* R, Eigen::Vector3d* t);

// Classic PnP on exactly 4 points: P3P (Grunert) on each triple, disambiguated by the reprojection
// error on all 4. points (4, 2) px. Returns false when no pose is found.
bool P3P4(const double* object_points, const double* points, const Eigen::Matrix3d& K, Eigen::Matrix3d* R,
          Eigen::Vector3d* t);

}  // namespace mvpnp
