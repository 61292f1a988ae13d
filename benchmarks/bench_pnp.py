"""Speed and accuracy of the multi-view PnP solver on TOD-like problems, beside its peers.

Problems: 1280x720, fx = fy = 675.6 px, rectified stereo baseline 0.12 m, object 0.45-1.0 m away,
9 keypoints (8 on a 5-10 cm object + its centre), anisotropic keypoint covariances (sigma 0.5-3 px)
and noise drawn from them. Timings are microseconds per solve, the median over repeats of the mean
over all problems, wall clock and CPU time (all threads of the process; on a shared machine the CPU
time is the steadier figure); accuracy is the median rotation (deg) / translation (mm) error to the
truth.

Usage: python benchmarks/bench_pnp.py [n_problems=2000] [repeats=5]
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's BLAS threads would spin on shared cores

import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from mvpvnet.pnp import epnp, solve_pnp, solve_stereo_pnp, solve_stereo_pnp_batch  # noqa: E402

K = np.array([[675.6, 0.0, 640.0], [0.0, 675.6, 360.0], [0.0, 0.0, 1.0]])
BASELINE = 0.12
N_KEYPOINTS = 9


def random_rotation(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_problems(n, seed=0):
    """Stacked TOD-like stereo problems (object in view of both cameras)."""
    rng = np.random.default_rng(seed)
    X = np.empty((n, N_KEYPOINTS, 3))
    R = np.empty((n, 3, 3))
    t = np.empty((n, 3))
    pts = np.empty((2, n, N_KEYPOINTS, 2))
    cov = np.empty((2, n, N_KEYPOINTS, 2, 2))
    b = 0
    while b < n:
        size = rng.uniform(0.05, 0.10)
        X[b] = rng.uniform(-size, size, (N_KEYPOINTS, 3))
        X[b, -1] = 0.0
        R[b] = random_rotation(rng)
        z = rng.uniform(0.45, 1.0)
        t[b] = [rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.2, 0.2) * z, z]
        ok = True
        for v, shift in enumerate((0.0, -BASELINE)):
            xc = X[b] @ R[b].T + t[b] + np.array([shift, 0.0, 0.0])
            uv = (xc @ K.T)[:, :2] / xc[:, 2:]
            a = rng.uniform(0, np.pi, N_KEYPOINTS)
            Q = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -2)
            s = rng.uniform(0.5, 3.0, (N_KEYPOINTS, 2))
            c = Q @ (s[..., None] ** 2 * np.eye(2)) @ np.swapaxes(Q, -1, -2)
            noise = np.einsum("nij,nj->ni", np.linalg.cholesky(c), rng.standard_normal((N_KEYPOINTS, 2)))
            pts[v, b] = uv + noise
            cov[v, b] = c
            ok &= bool(np.all((uv >= 0) & (uv < [1280, 720])))
        b += ok
    return X, R, t, pts, cov


def rot_err_deg(Ra, Rb):
    s = np.linalg.norm(Ra - Rb, axis=(-2, -1)) / (2 * math.sqrt(2))
    return np.degrees(2 * np.arcsin(np.minimum(1.0, s)))


def timed(fn, repeats, count):
    """fn() solves `count` problems and returns (R (B,3,3), t (B,3)); -> ((wall, cpu) us per solve, (R, t))."""
    times, cpu = [], []
    out = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append((time.perf_counter() - t0) / count * 1e6)
        cpu.append((time.process_time() - c0) / count * 1e6)
    return (float(np.median(times)), float(np.median(cpu))), out


def main(n_problems=2000, repeats=5):
    import cv2

    X, Rt, tt, pts, cov = make_problems(n_problems)
    L, Rr = pts
    CL, CR = cov
    B = n_problems
    rows = []  # (name, us, R, t, n_problems_timed, note)

    def loop(fn):
        def run():
            Rs, ts = np.empty((B, 3, 3)), np.empty((B, 3))
            for b in range(B):
                Rs[b], ts[b] = fn(b)
            return Rs, ts
        return run

    def ours(res):
        return res.R, res.t

    rows.append(("ours stereo weighted (Eq. 3.2)",
                 *timed(loop(lambda b: ours(solve_stereo_pnp(X[b], L[b], Rr[b], K, BASELINE, CL[b], CR[b]))),
                        repeats, B), B, "single calls"))
    rows.append(("ours stereo unweighted (Eq. 3.1)",
                 *timed(loop(lambda b: ours(solve_stereo_pnp(X[b], L[b], Rr[b], K, BASELINE))), repeats, B), B,
                 "single calls"))
    rows.append(("ours mono weighted (PVNet)",
                 *timed(loop(lambda b: ours(solve_pnp(X[b], L[b], K, CL[b]))), repeats, B), B, "left view"))
    rows.append(("ours mono unweighted",
                 *timed(loop(lambda b: ours(solve_pnp(X[b], L[b], K))), repeats, B), B, "left view"))
    n_cores = os.cpu_count() or 1

    def batch(weighted, n_threads):
        def run():
            r = solve_stereo_pnp_batch(X, L, Rr, K, BASELINE, CL if weighted else None, CR if weighted else None,
                                       n_threads=n_threads)
            return r.R, r.t
        return run

    for nt in sorted({1, n_cores}):
        rows.append(("ours stereo weighted, batch", *timed(batch(True, nt), repeats, B), B,
                     f"{nt} thread{'s' if nt > 1 else ''}"))
    for nt in sorted({1, n_cores}):
        rows.append(("ours stereo unweighted, batch", *timed(batch(False, nt), repeats, B), B,
                     f"{nt} thread{'s' if nt > 1 else ''}"))

    def cv2_solve(flag):
        def one(b):
            ok, rvec, tvec = cv2.solvePnP(X[b], L[b], K, None, flags=flag)
            return cv2.Rodrigues(rvec)[0], tvec.ravel()
        return one

    rows.append(("cv2.solvePnP ITERATIVE", *timed(loop(cv2_solve(cv2.SOLVEPNP_ITERATIVE)), repeats, B), B,
                 "left view"))
    rows.append(("cv2.solvePnP SQPNP", *timed(loop(cv2_solve(cv2.SOLVEPNP_SQPNP)), repeats, B), B, "left view"))
    rows.append(("cv2.solvePnP EPNP", *timed(loop(cv2_solve(cv2.SOLVEPNP_EPNP)), repeats, B), B, "left view"))

    inits = [epnp(X[b], L[b], K) for b in range(B)]  # shared starting poses for the refiners (not timed)
    try:
        import poselib
    except ImportError:
        poselib = None
    if poselib is not None:
        cam = {"model": "PINHOLE", "width": 1280, "height": 720, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
        ext = [poselib.CameraPose(), poselib.CameraPose()]
        ext[1].t = [-BASELINE, 0.0, 0.0]

        def pl(b):
            p0 = poselib.CameraPose()
            p0.R = inits[b][0]
            p0.t = inits[b][1]
            pose, _ = poselib.refine_generalized_absolute_pose([L[b], Rr[b]], [X[b], X[b]], p0, ext, [cam, cam])
            return pose.R, pose.t

        rows.append(("PoseLib refine_generalized_absolute_pose", *timed(loop(pl), repeats, B), B,
                     "both views, unweighted, from EPnP"))
    else:
        print("note: poselib is not installed (pip install '.[bench]'); its row is skipped")

    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    n_ref = min(B, 200)
    W = [np.swapaxes(np.linalg.cholesky(np.linalg.inv(c)), -1, -2) for c in (CL, CR)]

    def ref_residuals(x, b):
        Rm = Rotation.from_rotvec(x[:3]).as_matrix()
        out = []
        for v, shift in enumerate((0.0, -BASELINE)):
            xc = X[b] @ Rm.T + x[3:] + np.array([shift, 0.0, 0.0])
            r = (xc @ K.T)[:, :2] / xc[:, 2:] - pts[v, b]
            out.append(np.einsum("nij,nj->ni", W[v][b], r).ravel())
        return np.concatenate(out)

    def ref_run():
        Rs, ts = np.empty((n_ref, 3, 3)), np.empty((n_ref, 3))
        for b in range(n_ref):
            x0 = np.concatenate([Rotation.from_matrix(inits[b][0]).as_rotvec(), inits[b][1]])
            s = least_squares(ref_residuals, x0, args=(b,), method="lm")
            Rs[b], ts[b] = Rotation.from_rotvec(s.x[:3]).as_matrix(), s.x[3:]
        return Rs, ts

    rows.append(("scipy least_squares reference", *timed(ref_run, max(1, repeats // 2), n_ref), n_ref,
                 "stereo weighted, from EPnP"))

    base_us = rows[0][1][0]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nTOD-like problems: {B}, repeats: {repeats}, cores: {n_cores}, load average (1 min) {load:.1f}; "
          f"time = median over repeats of us per solve\n")
    print("| solver | us / solve | CPU us / solve | x ours stereo weighted | solves / s | median rot err (deg) | "
          "median t err (mm) | problems | note |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for name, (us, cpu_us), (Rs, ts), count, note in rows:
        rerr = np.median(rot_err_deg(Rs, Rt[:count]))
        terr = np.median(np.linalg.norm(ts - tt[:count], axis=1)) * 1e3
        print(f"| {name} | {us:.1f} | {cpu_us:.1f} | {us / base_us:.2f} | {1e6 / us:,.0f} | {rerr:.3f} | {terr:.2f} | "
              f"{count} | {note} |")


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:3]]
    main(*args)
