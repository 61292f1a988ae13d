// B independent problems on a few threads.
#include <Eigen/Core>
#include <algorithm>
#include <exception>
#include <thread>

#include "pnp/mvpnp.h"
#include "pnp/validate.h"

namespace mvpnp {

void SolveBatch(const std::vector<BatchProblem>& problems, int n, const Options& options, int n_threads,
                std::vector<Result>* results, std::vector<std::string>* errors) {
  const size_t B = problems.size();
  results->assign(B, Result());
  errors->assign(B, std::string());
  if (B == 0) return;
  if (n_threads <= 0) n_threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  n_threads = static_cast<int>(std::min<size_t>(n_threads, B));
  // Static split into contiguous chunks: every thread writes only its own rows, nothing is shared
  // (solves cost about the same, so dynamic scheduling buys nothing).
  auto work = [&](int part) {
    const size_t begin = B * part / n_threads, end = B * (part + 1) / n_threads;
    for (size_t b = begin; b < end; ++b) {
      try {
        const BatchProblem& pb = problems[b];
        if (pb.initial_pose != nullptr) {
          Options ob = options;
          if (!detail::AllFinite(pb.initial_pose, 16)) detail::Fail("initial_pose", "must be finite");
          const Eigen::Matrix4d T = Eigen::Map<const detail::RowMat4>(pb.initial_pose);
          ob.has_initial_pose = true;
          ob.initial_R = T.topLeftCorner<3, 3>();
          ob.initial_t = T.topRightCorner<3, 1>();
          (*results)[b] = Solve(pb.object_points, n, pb.views, ob);
        } else {
          (*results)[b] = Solve(pb.object_points, n, pb.views, options);
        }
      } catch (const std::exception& e) {
        (*errors)[b] = e.what();
      }
    }
  };
  std::vector<std::thread> pool;
  pool.reserve(n_threads - 1);
  for (int i = 1; i < n_threads; ++i) pool.emplace_back(work, i);
  work(0);
  for (auto& th : pool) th.join();
}

}  // namespace mvpnp
