// Input validation and the validated form of a view, shared by every stage of the solver.
// Every check throws InputError whose message starts with the offending argument's name.
#pragma once

#include <Eigen/Core>

#include <limits>
#include <string>
#include <vector>

#include "pnp/mvpnp.h"

namespace mvpnp {
namespace detail {

using Eigen::Matrix3d;
using Eigen::Matrix4d;
using Eigen::Vector2d;
using Eigen::Vector3d;
using RowMat3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
using RowMat4 = Eigen::Matrix<double, 4, 4, Eigen::RowMajor>;

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kMinDepth = 1e-9;  // m; points closer than this to a camera plane are unusable
// px; keypoints of a view spread less than this (RMS distance from their mean) show the object as a
// point: no pose follows from them, and a solution whose keypoints project so close together lies at
// "infinity" (the minimiser stops there because nothing changes, not because it fits).
constexpr double kMinSpreadPx = 0.1;

// The name of every view's points at once in error messages ("points", "left_points/right_points").
std::string AllPointsName(Naming naming);

[[noreturn]] void Fail(const std::string& name, const std::string& what);
std::string Num(double x);
bool AllFinite(const double* p, int k);
// |R^T R - I| small and det > 0.
bool IsRotation(const Matrix3d& R, double tol = 1e-6);

// One view after validation.
struct View {
  const double* points;
  const double* cov;
  Matrix3d K;
  Matrix3d R;  // camera_v <- reference
  Vector3d t;
  std::vector<int> valid_idx;  // keypoints usable in this view
  std::vector<double> trace;   // covariance trace per valid_idx entry
  std::vector<Eigen::Matrix2d> W;  // residual weight per valid_idx entry
  double score = kInf;  // see Result::view_scores
  bool rejected = false;
};

void CheckOptions(const Options& o);
// n >= 4 finite keypoints, neither coincident nor collinear.
void CheckObjectPoints(const double* X, int n);
// Validates view v (n keypoints) and computes its weights and score.
View MakeView(const ViewData& d, int v, int n, bool has_cov, const Options& o);
// The usable keypoints of a view fix no pose: fewer than 3, spread below kMinSpreadPx, or on one line.
bool Degenerate(const View& view);
// RMS distance of 2D points from their mean, from their sums (shifted by a point of theirs, which keeps
// the difference of sums exact enough): n points, sum and sum of squares of (p - shift).
double Spread(int n, const Vector2d& sum, double sum_sq);

// Model point, observation and residual weight of usable keypoint j of a view.
template <class Obs>
void FillPointAndWeight(const double* X, const View& view, size_t j, Obs* ob) {
  const int i = view.valid_idx[j];
  for (int c = 0; c < 3; ++c) ob->X[c] = X[3 * i + c];
  ob->uv[0] = view.points[2 * i];
  ob->uv[1] = view.points[2 * i + 1];
  const Eigen::Matrix2d& W = view.W[j];
  ob->W[0] = W(0, 0);
  ob->W[1] = W(0, 1);
  ob->W[2] = W(1, 0);
  ob->W[3] = W(1, 1);
}

}  // namespace detail
}  // namespace mvpnp
