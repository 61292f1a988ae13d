// Multi-view PnP on Ceres (thesis Eqs. 3.1 / 3.2, docs/design.md "Multi-view PnP").
//
// One implementation for 1, 2 or N calibrated views. Unknowns: the object pose (R, t) in the
// reference frame, x_ref = R X + t. View v sees x_v = R_v x_ref + t_v (T_v = camera_v <- reference)
// and projects it with its intrinsics K_v. Every input is validated before the minimiser sees it,
// so bad input throws InputError (message starts with the argument's name) and never aborts.
#pragma once

#include <Eigen/Core>

#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "minimal/minimal.h"  // Epnp, P3P4

namespace mvpnp {

// Bad input. what() starts with the name of the offending argument (e.g. "left_cov: ...").
class InputError : public std::invalid_argument {
 public:
  using std::invalid_argument::invalid_argument;
};

enum class Weighting : int {
  kNone = 0,         // Eq. 3.1: plain pixel residuals
  kMahalanobis = 1,  // Eq. 3.2: residual whitened by L^T, L L^T = Sigma^-1 (default)
  kInverseCov = 2,   // residual multiplied by Sigma^-1 (squares the weights; ablation only)
};

enum class Init : int {
  kAuto = 0,            // lowest_variance with covariances, else epnp
  kLowestVariance = 1,  // P3P on the triples of the 4 lowest-variance keypoints of the best view
  kTriangulate = 2,     // rectified stereo: disparity -> 3D, then Kabsch
  kEpnp = 3,            // EPnP on all valid keypoints of the best view
  kGiven = 4,           // the caller's pose
};

enum class Loss : int { kNone = 0, kHuber = 1, kCauchy = 2 };

// The option names callers use (the Python API takes these strings), the one table of them. The
// first entry of each is the default. Init::kAuto has no name: callers pass None for it.
template <class E>
struct EnumName {
  const char* name;
  E value;
};
inline constexpr EnumName<Weighting> kWeightingNames[] = {
    {"mahalanobis", Weighting::kMahalanobis}, {"none", Weighting::kNone}, {"inverse_cov", Weighting::kInverseCov}};
inline constexpr EnumName<Init> kInitNames[] = {{"lowest_variance", Init::kLowestVariance},
                                                {"triangulate", Init::kTriangulate},
                                                {"epnp", Init::kEpnp},
                                                {"given", Init::kGiven}};
inline constexpr EnumName<Loss> kLossNames[] = {{"none", Loss::kNone}, {"huber", Loss::kHuber}, {"cauchy", Loss::kCauchy}};

// Parses an option name; throws InputError("<arg>: expected one of (...), got '<name>'").
Weighting ParseWeighting(const std::string& name);
Init ParseInit(const std::string& name);
Loss ParseLoss(const std::string& name);

// How argument names are spelled in error messages.
enum class Naming : int {
  kMono = 0,    // points, cov, valid, K, initial_pose
  kStereo = 1,  // left_points / right_points, left_cov, ..., baseline
  kMulti = 2,   // points[v], cov[v], valid[v], K[v], T_cam_ref[v]
};

// The arguments of one view, and the name of view v's in error messages as `naming` spells it
// ("left_cov", "K[2]", "baseline" for the extrinsics of a rectified pair, ...).
enum class ViewArg : int { kPoints, kCov, kValid, kK, kT };
std::string ArgName(Naming naming, ViewArg arg, int v);

// One view. Pointers are row-major float64 (valid: one byte per keypoint, nonzero = usable) and
// must stay alive during the call. cov / valid may be null (no covariances / all valid).
struct ViewData {
  const double* points = nullptr;     // (n, 2) px
  const double* cov = nullptr;        // (n, 2, 2) px^2, or null
  const std::uint8_t* valid = nullptr;  // (n,), or null
  const double* K = nullptr;          // (3, 3)
  const double* T_cam_ref = nullptr;  // (4, 4)
};

inline constexpr int kMaxIterations = 1000000;  // the most Levenberg-Marquardt steps a solve may be given

struct Options {
  Weighting weighting = Weighting::kMahalanobis;
  Init init = Init::kAuto;
  double reject_ratio = 3.0;   // worst view score > ratio * best -> worst view dropped; inf = never
  Loss loss = Loss::kNone;
  double loss_scale = 2.0;     // robust loss scale, in units of the (weighted) residual
  int max_iterations = 50;     // at most this many LM steps, 1 .. kMaxIterations
  bool has_initial_pose = false;
  Eigen::Matrix3d initial_R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d initial_t = Eigen::Vector3d::Zero();
  Naming naming = Naming::kMulti;
};

struct Result {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
  double cost = 0.0;                 // final cost: 0.5 * sum_i rho(|r_i|^2), r weighted; NaN if the
                                     // start pose puts a used point behind its camera
  std::vector<double> rms_px;        // (V,) plain pixel RMS over each view's valid keypoints
  // Levenberg-Marquardt steps tried (ceres::TinySolver), accepted or rejected.
  int iterations = 0;
  // The minimiser stopped on a convergence test (gradient, relative step, cost or cost change too
  // small, not HIT_MAX_ITERATIONS), every used point lies in front of its camera, and the pose is not
  // at infinity: in some used view the keypoints project at least detail::kMinSpreadPx (0.1 px, RMS
  // distance from their mean) apart.
  bool converged = false;
  std::vector<std::uint8_t> views_used;  // (V,) 1 where the view entered the solve
  // (V,) the view's score for choosing the best view and rejecting the worst (px^2, lower = more
  // certain): the sum of the covariance traces of its 4 lowest-variance valid keypoints (with k < 4
  // valid keypoints: their sum * 4 / k); inf for a view without valid keypoints, NaN for every view
  // when no covariances are given (no score exists then).
  std::vector<double> view_scores;
  std::string init;                  // which initialisation ran
  // Gauss-Newton covariance of the pose error e = (rotvec(R_hat R_true^T), t_hat - t_true): rotation
  // (rad) perturbed on the left, in the reference frame, then translation (m); rows/cols in that
  // order. Computed from the whitened Jacobian at the returned pose over the used observations:
  // cov = H^-1 (sum_k J_k^T W_k Sigma_k W_k^T J_k) H^-1, H = sum_k J_k^T J_k (J_k = W_k dr/de), which is
  // H^-1 for the Mahalanobis weighting (W Sigma W^T = I). NaN when it has no meaning: no covariances
  // given, a robust loss, a solve that did not converge, or H rank-deficient.
  Eigen::Matrix<double, 6, 6> cov = Eigen::Matrix<double, 6, 6>::Constant(std::numeric_limits<double>::quiet_NaN());
};

// Solves the N-view problem. object_points: (n, 3) m. Throws InputError on bad input, including
// keypoints that coincide (spread below 0.1 px) or lie on one line in every view used.
Result Solve(const double* object_points, int n, const std::vector<ViewData>& views,
             const Options& options);

// B independent problems on n_threads threads (<= 0: all cores). problems[b] is (object_points, views);
// a problem whose input is bad gets its message in errors[b] and is otherwise left default.
struct BatchProblem {
  const double* object_points = nullptr;
  std::vector<ViewData> views;
  const double* initial_pose = nullptr;  // (4, 4) row-major, or null: options' pose (if any) is used
};
void SolveBatch(const std::vector<BatchProblem>& problems, int n, const Options& options,
                int n_threads, std::vector<Result>* results, std::vector<std::string>* errors);

int version();

}  // namespace mvpnp
