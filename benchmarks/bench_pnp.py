"""Speed and accuracy of the multi-view PnP solver on TOD-like problems, beside its peers.

Problems: 1280x720, fx = fy = 675.6 px, rectified stereo baseline 0.12 m, object 0.45-1.0 m away,
9 keypoints (8 on a 5-10 cm object + its centre), anisotropic keypoint covariances (sigma 0.5-3 px)
and noise drawn from them. Timings are microseconds per solve, the median over repeats of the mean
over all problems, wall clock and CPU time (all threads of the process; on a shared machine the CPU
time is the steadier figure); accuracy is the median rotation (deg) / translation (mm) error to the
truth.

The scaling table runs the 1-thread batch alone, on 2 threads, and as 2 single-thread processes
side by side on the same problems: if the processes scale and the threads do not, the cause is in
the solver; if neither scales, the machine (shared or hyper-threaded cores) is the cause.

Every table is headed by the CPU model, its bf16 / AMX flags, the cores and the load average.

Usage: python benchmarks/bench_pnp.py [n_problems=2000] [repeats=5]
       python benchmarks/bench_pnp.py --ab OLD_PYTHONPATH NEW_PYTHONPATH [rounds=6] [n_problems=2000]
The second form times our own solves for two builds of mvpvnet (e.g. a checkout of an older commit
with its extension built), alternating them process by process, so that both see the same load.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's BLAS threads would spin on shared cores

import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from mvpvnet.pnp.api import epnp, solve_pnp, solve_stereo_pnp, solve_stereo_pnp_batch  # noqa: E402

K = np.array([[675.6, 0.0, 640.0], [0.0, 675.6, 360.0], [0.0, 0.0, 1.0]])
BASELINE = 0.12
N_KEYPOINTS = 9

GOAL_STEREO_WEIGHTED_US = 20.0
GOAL_HUBER_STEREO_US = 15.0
GOAL_BATCH_SPEEDUP = 1.8  # 2 threads over 1, on 2 free cores


def machine_line():
    """CPU model, bf16 / AMX flags, cores and load average, from /proc."""
    model, flags = "unknown CPU", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                key = key.strip()
                if key == "model name" and model == "unknown CPU":
                    model = val.strip()
                elif key == "flags" and not flags:
                    flags = set(val.split())
    except OSError:
        pass
    bf16 = ", ".join(f"{f} {'yes' if f in flags else 'no'}" for f in ("avx512_bf16", "amx_bf16"))
    try:
        with open("/proc/loadavg") as f:
            load = " ".join(f.read().split()[:3])
    except OSError:
        load = "n/a"
    return f"CPU: {model}; {bf16}; cores: {os.cpu_count()}; load average (1/5/15 min): {load}"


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


def batch_worker(n_problems, repeats):
    """One process of the side-by-side run: waits for 'go' on stdin, prints us per solve (1 thread)."""
    X, _, _, pts, cov = make_problems(n_problems)
    solve_stereo_pnp_batch(X, pts[0], pts[1], K, BASELINE, cov[0], cov[1], n_threads=1)  # warm up
    print("ready", flush=True)
    sys.stdin.readline()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solve_stereo_pnp_batch(X, pts[0], pts[1], K, BASELINE, cov[0], cov[1], n_threads=1)
        times.append((time.perf_counter() - t0) / n_problems * 1e6)
    print(f"{float(np.median(times))}", flush=True)


def spin_worker(n):
    """Control without the solver: a pure-Python loop; prints its wall time in s after 'go'."""
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i
    print(f"{time.perf_counter() - t0}", flush=True)


def together(args, n_proc):
    """Starts n_proc copies of this script with args, releases them at once, returns their outputs."""
    cmd = [sys.executable, os.path.abspath(__file__), *map(str, args)]
    procs = [subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(n_proc)]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    out = [float(p.stdout.readline()) for p in procs]
    for p in procs:
        p.wait()
    return out


def scaling_table(X, pts, cov, repeats):
    B = len(X)
    rows = []  # (name, 1-worker value, 2-worker value, unit) with value = time per unit of work

    def run(nt, weighted):
        def f():
            r = solve_stereo_pnp_batch(X, pts[0], pts[1], K, BASELINE, cov[0] if weighted else None,
                                       cov[1] if weighted else None, n_threads=nt)
            return r.R, r.t
        return f

    for label, weighted in (("weighted", True), ("unweighted", False)):
        # interleaved, so that a change in the machine's load hits both alike
        one, two = [], []
        for _ in range(repeats):
            one.append(timed(run(1, weighted), 1, B)[0])
            two.append(timed(run(2, weighted), 1, B)[0])
        (w1, c1), (w2, c2) = np.median(one, 0), np.median(two, 0)
        rows.append((f"stereo {label}, batch, 2 threads vs 1 (CPU us / solve {c1:.2f} vs {c2:.2f})", w1, w2))
    alone = np.median([together(["--batch-worker", B, repeats], 1)[0] for _ in range(3)])
    both = [together(["--batch-worker", B, repeats], 2) for _ in range(3)]
    both = np.median([1.0 / sum(1.0 / x for x in b) for b in both])  # us per solve of the pair together
    rows.append(("stereo weighted, 2 single-thread processes side by side", alone, both))
    spin_n = 5_000_000
    s_alone = np.median([together(["--spin-worker", spin_n], 1)[0] for _ in range(3)])
    s_both = np.median([max(together(["--spin-worker", spin_n], 2)) / 2 for _ in range(3)])
    rows.append(("control: pure-Python loop, 2 processes side by side (s per loop)", s_alone, s_both))
    print(f"\n{machine_line()}")
    print(f"Batch scaling: {B} problems, median of {repeats} interleaved runs; speedup = (time per solve, 1 worker) / "
          f"(time per solve, 2 workers together); goal >= {GOAL_BATCH_SPEEDUP} on 2 free cores\n")
    print("| run | 1 worker | 2 workers (aggregate) | speedup | goal |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, one, two in rows:
        print(f"| {name} | {one:.2f} | {two:.2f} | {one / two:.2f} | >= {GOAL_BATCH_SPEEDUP} |")
    print("\nThe control runs no solver: where it does not scale either, the second core is busy with other "
          "work (see the load average) and no batch can scale there.")


OURS = {  # name -> (loss, weighted, batch)
    "stereo weighted, single calls": ("none", True, False),
    "stereo weighted Huber, single calls": ("huber", True, False),
    "stereo weighted Cauchy, single calls": ("cauchy", True, False),
    "stereo weighted, batch 1 thread": ("none", True, True),
    "stereo weighted Huber, batch 1 thread": ("huber", True, True),
    "stereo unweighted, batch 1 thread": ("none", False, True),
}


def ours_worker(n_problems):
    """Prints 'name wall_us cpu_us' per row of OURS for the mvpvnet on sys.path (median of 3)."""
    X, _, _, pts, cov = make_problems(n_problems)
    for name, (loss, weighted, batch) in OURS.items():
        cl, cr = (cov[0], cov[1]) if weighted else (None, None)
        if batch:
            def fn():
                solve_stereo_pnp_batch(X, pts[0], pts[1], K, BASELINE, cl, cr, loss=loss, n_threads=1)
                return None
        else:
            def fn():
                for b in range(n_problems):
                    solve_stereo_pnp(X[b], pts[0, b], pts[1, b], K, BASELINE, None if cl is None else cl[b],
                                     None if cr is None else cr[b], loss=loss)
        (wall, cpu), _ = timed(fn, 3, n_problems)
        print(f"{name}\t{wall}\t{cpu}", flush=True)


def ab(old, new, rounds=6, n_problems=2000):
    res = {"before": {}, "after": {}}
    for _ in range(rounds):
        for label, path in (("before", old), ("after", new)):
            env = dict(os.environ, PYTHONPATH=path)
            out = subprocess.run([sys.executable, os.path.abspath(__file__), "--ours-worker", str(n_problems)],
                                 env=env, capture_output=True, text=True, check=True).stdout
            for line in out.strip().splitlines():
                name, wall, cpu = line.split("\t")
                res[label].setdefault(name, []).append((float(wall), float(cpu)))
    print(f"\n{machine_line()}")
    print(f"Before / after: {n_problems} TOD-like problems, {rounds} alternating rounds (each the median of 3 "
          f"runs); us per solve, median over rounds (wall / CPU)\n  before: {old}\n  after:  {new}\n")
    goals = {"stereo weighted, single calls": GOAL_STEREO_WEIGHTED_US,
             "stereo weighted Huber, single calls": GOAL_HUBER_STEREO_US}
    print("| solve | before wall | before CPU | after wall | after CPU | CPU speedup | goal us |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in OURS:
        b, a = np.median(res["before"][name], 0), np.median(res["after"][name], 0)
        g = f"<= {goals[name]:g}" if name in goals else ""
        print(f"| {name} | {b[0]:.1f} | {b[1]:.1f} | {a[0]:.1f} | {a[1]:.1f} | {b[1] / a[1]:.2f} | {g} |")


def main(n_problems=2000, repeats=5):
    import cv2

    X, Rt, tt, pts, cov = make_problems(n_problems)
    L, Rr = pts
    CL, CR = cov
    B = n_problems
    rows = []  # (name, (us, cpu us), (R, t), n_problems_timed, note, goal us or None)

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
                        repeats, B), B, "single calls", GOAL_STEREO_WEIGHTED_US))
    rows.append(("ours stereo weighted, Huber",
                 *timed(loop(lambda b: ours(solve_stereo_pnp(X[b], L[b], Rr[b], K, BASELINE, CL[b], CR[b],
                                                             loss="huber"))), repeats, B), B, "single calls",
                 GOAL_HUBER_STEREO_US))
    rows.append(("ours stereo weighted, Cauchy",
                 *timed(loop(lambda b: ours(solve_stereo_pnp(X[b], L[b], Rr[b], K, BASELINE, CL[b], CR[b],
                                                             loss="cauchy"))), repeats, B), B, "single calls", None))
    rows.append(("ours stereo unweighted (Eq. 3.1)",
                 *timed(loop(lambda b: ours(solve_stereo_pnp(X[b], L[b], Rr[b], K, BASELINE))), repeats, B), B,
                 "single calls", None))
    rows.append(("ours mono weighted (PVNet)",
                 *timed(loop(lambda b: ours(solve_pnp(X[b], L[b], K, CL[b]))), repeats, B), B, "left view", None))
    rows.append(("ours mono unweighted",
                 *timed(loop(lambda b: ours(solve_pnp(X[b], L[b], K))), repeats, B), B, "left view", None))

    def batch(weighted, n_threads, loss="none"):
        def run():
            r = solve_stereo_pnp_batch(X, L, Rr, K, BASELINE, CL if weighted else None, CR if weighted else None,
                                       loss=loss, n_threads=n_threads)
            return r.R, r.t
        return run

    rows.append(("ours stereo weighted, batch", *timed(batch(True, 1), repeats, B), B, "1 thread", None))
    rows.append(("ours stereo weighted Huber, batch", *timed(batch(True, 1, "huber"), repeats, B), B, "1 thread",
                 None))
    rows.append(("ours stereo unweighted, batch", *timed(batch(False, 1), repeats, B), B, "1 thread", None))

    def cv2_solve(flag):
        def one(b):
            ok, rvec, tvec = cv2.solvePnP(X[b], L[b], K, None, flags=flag)
            return cv2.Rodrigues(rvec)[0], tvec.ravel()
        return one

    rows.append(("cv2.solvePnP ITERATIVE", *timed(loop(cv2_solve(cv2.SOLVEPNP_ITERATIVE)), repeats, B), B,
                 "left view", None))
    rows.append(("cv2.solvePnP SQPNP", *timed(loop(cv2_solve(cv2.SOLVEPNP_SQPNP)), repeats, B), B, "left view",
                 None))
    rows.append(("cv2.solvePnP EPNP", *timed(loop(cv2_solve(cv2.SOLVEPNP_EPNP)), repeats, B), B, "left view",
                 None))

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
                     "both views, unweighted, from EPnP", None))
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
                 "stereo weighted, from EPnP", None))

    base_us = rows[0][1][0]
    print(f"\n{machine_line()}")
    print(f"TOD-like problems: {B}, repeats: {repeats}, threads: 1 (single calls and batch rows); "
          f"time = median over repeats of us per solve\n")
    print("| solver | us / solve | goal us | CPU us / solve | x ours stereo weighted | solves / s | "
          "median rot err (deg) | median t err (mm) | problems | note |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for name, (us, cpu_us), (Rs, ts), count, note, goal in rows:
        rerr = np.median(rot_err_deg(Rs, Rt[:count]))
        terr = np.median(np.linalg.norm(ts - tt[:count], axis=1)) * 1e3
        g = f"<= {goal:g}" if goal is not None else ""
        print(f"| {name} | {us:.1f} | {g} | {cpu_us:.1f} | {us / base_us:.2f} | {1e6 / us:,.0f} | {rerr:.3f} | "
              f"{terr:.2f} | {count} | {note} |")

    scaling_table(X, pts, cov, repeats)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--batch-worker":
        batch_worker(int(sys.argv[2]), int(sys.argv[3]))
    elif len(sys.argv) > 1 and sys.argv[1] == "--spin-worker":
        spin_worker(int(sys.argv[2]))
    elif len(sys.argv) > 1 and sys.argv[1] == "--ours-worker":
        ours_worker(int(sys.argv[2]))
    elif len(sys.argv) > 1 and sys.argv[1] == "--ab":
        ab(sys.argv[2], sys.argv[3], *[int(a) for a in sys.argv[4:6]])
    else:
        args = [int(a) for a in sys.argv[1:3]]
        main(*args)
