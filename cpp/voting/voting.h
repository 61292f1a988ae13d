// The two inner loops of RANSAC voting (python/mvpvnet/voting/ransac.py) as tight CPU kernels: the Eq. 2.2
// inlier counts of many hypotheses and the least-squares refinement of the winners. Both take the
// half-plane form of the inlier cones built by mvpvnet.voting.stages.cone_planes, so a pixel supports
// a point h iff b1 = n1 . h + o1 < 0 and b2 = n2 . h + o2 < 0 (float32, like the PyTorch path).
// No Ceres, no Eigen, no Python: plain loops the compiler vectorises.
#pragma once

#include <cstdint>

namespace mvpnp {
namespace voting {

// SelectPixels, GatherVotes, ConePlanes and DrawHypotheses reproduce mvpvnet.voting.stages' float32
// arithmetic operation by operation (built without FMA contraction), so for the same inputs they
// return the PyTorch stages' values bit for bit; CountInliers' three-term sums may round differently
// from a matrix product's, and RefineKeypoints / HypothesisDistribution sum in float64.

// count (B,) out: the object pixels (mask (B, HW) != 0) of each image.
void CountObjectPixels(const uint8_t* mask, int B, int64_t HW, int64_t* count);

// The kept pixels of each image b: of its object pixels (mask (B, HW) != 0), taken in raster order
// with one key each from keys (image after image), the P with the smallest keys (ties: the earlier
// pixel), listed in raster order. idx (B, P) out (padding 0), count (B,) out = min(object pixels, P).
// False when n_keys is not the number of object pixels.
bool SelectPixels(const uint8_t* mask, const float* keys, int64_t n_keys, int B, int64_t HW, int P, int64_t* idx,
                  int64_t* count);

// VotePixels of the kept pixels idx (B, P) (flat indices into H x W; the first count[b] are object
// pixels, the rest padding) and a vector field read through its element strides (B, K, 2, H, W).
//   uv: (B, 2, P) out, pixel centres minus centre (B, 2) out, the mean of the object pixels;
//   direction: (B, K, 2, P) out, unit votes, 0 where usable (B, K, P) out is 0.
void GatherVotes(const int64_t* idx, const int64_t* count, int B, int P, const float* field, const int64_t* strides,
                 int K, int W, float* uv, float* centre, float* direction, uint8_t* usable);

// The two half-planes of each pixel's inlier cone (mvpvnet.voting.stages.cone_planes): (B * K, 3, 2P).
void ConePlanes(const float* uv, const float* direction, const uint8_t* usable, int B, int K, int P, float tan_half,
                float* planes);

// Hypotheses from the uniform numbers r (Q, N, 2) in [0, 1) (mvpvnet.voting.stages.draw_hypotheses):
// points (Q, 2, N) out, ok (Q, N) out. Q = B * K; pixel counts count (B,).
void DrawHypotheses(const float* uv, const float* direction, const uint8_t* usable, const int64_t* count, int B,
                    int K, int P, const float* r, int N, float parallel_sin, float far_px, float* points, uint8_t* ok);

// counts[q * N + n] = number of pixels p < P of problem q whose cone holds points[q, n].
//   planes: (Q, 3, 2P) float32 rows (nx, ny, offset); columns p and P + p are pixel p's two half-planes.
//   points: (Q, 2, N) float32 (x row, then y row), in the planes' coordinates.
//   counts: (Q, N) int32 out. Problems are split over n_threads threads (<= 0: one).
void CountInliers(const float* planes, const float* points, int Q, int P, int N, int32_t* counts, int n_threads);

// Refines x[q] (Q = B * K points, float64, in/out) over its inlier votes: one linear step (the point
// nearest the inlier lines, each weighted by 1 / distance^2), then `iterations` Gauss-Newton steps on
// sin(angle(vote, p -> x)); inliers re-selected before each step; a (near) singular 2x2 system leaves
// x as it is. Sums in float64.
//   uv: (B, 2, P) pixel coordinates; direction: (B, K, 2, P) unit votes; planes as above (Q = B * K).
void RefineKeypoints(const float* uv, const float* direction, const float* planes, int B, int K, int P,
                     int iterations, double* x, int n_threads);

// Eq. 2.3 weighted mean and Eq. 2.4 covariance of the `topk` best-supported hypotheses (all when
// topk <= 0 or >= N; ties keep the lower index, as a stable sort by decreasing weight):
//   points (Q, 2, N), weights (Q, N) -> mean (Q, 2), cov (Q, 2, 2), weight_sum (Q,) float64 out.
void HypothesisDistribution(const float* points, const int32_t* weights, int Q, int N, int topk, double* mean,
                            double* cov, double* weight_sum);

}  // namespace voting
}  // namespace mvpnp
