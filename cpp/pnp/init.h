// The starting pose of the minimisation: P3P on the lowest-variance keypoints, EPnP, stereo
// triangulation, or the caller's pose.
#pragma once

#include <string>
#include <vector>

#include "pnp/validate.h"

namespace mvpnp {
namespace detail {

// Pose of the object in the reference frame from a pose in camera v.
void CameraToReference(const View& view, const Matrix3d& Rc, const Vector3d& tc, Matrix3d* R, Vector3d* t);

// 0.5 * sum |W r|^2 over the usable observations of views not rejected (inf if a point is behind).
// Stops early, returning a partial sum >= bound, once the cost cannot fall below bound.
double WeightedCost(const double* X, const std::vector<View>& views, const Matrix3d& R, const Vector3d& t,
                    double bound = kInf);

// Rectified stereo: disparity -> 3D in the reference frame, then Kabsch.
void TriangulateInit(const double* X, int n, const std::vector<View>& views, const std::vector<ViewData>& data,
                     Matrix3d* R, Vector3d* t);

// Runs the initialisation o.init asks for (kAuto resolved here) on the validated views; returns the
// name of the one that ran ("epnp" also when the lowest-variance 4-point set was degenerate).
std::string Initialise(const double* X, int n, const std::vector<View>& views, const std::vector<ViewData>& data,
                       bool has_cov, const Options& o, Matrix3d* R0, Vector3d* t0);

}  // namespace detail
}  // namespace mvpnp
