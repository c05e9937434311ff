#!/usr/bin/env python3
"""Solve neuropilot's free-space system with pyamg and scipy, and run neuropilot's own bench, in one run.

    pip install -r benches/requirements.txt
    cargo build --release
    python3 benches/compare_pyamg.py --cells 256,256 --obstacles 0.2 --seed 1

1. `neuropilot export laplacian` writes the free-space Laplacian L (MatrixMarket) and the right-hand
   sides I of successive ticks (the plant moved one lattice step per tick, the target fixed).
2. pyamg: Ruge-Stueben and smoothed aggregation, each as a CG preconditioner; set-up timed apart
   from the solves; every tick solved from a zero guess ("cold", as pyamg is usually timed) and from
   the previous tick's solution ("warm", as neuropilot does), to the same relative residual
   ||I - L sigma|| / ||I|| (checked on the true residual; pyamg's tolerance is tightened until it holds).
3. scipy: sparse LU (SuperLU) of the grounded Laplacian (one node per component removed: the
   Neumann system is singular), factored once, solved per tick.
4. `neuropilot bench solve` on the same problem.

Prints one JSON object (all times in seconds, medians over the ticks) and a table of the ratios.
"""

import os

# one thread each, as neuropilot runs: the machines are small and shared, and a BLAS spinning on
# busy cores makes small dots very slow
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import pyamg
import scipy
import scipy.io
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as sla


def true_res(A, b, x):
    return float(np.linalg.norm(b - A @ x) / np.linalg.norm(b))


def median(v):
    return float(statistics.median(v)) if v else float("nan")


def bench_amg(name, build, A, B, tol):
    t = time.perf_counter()
    ml = build(A)
    setup = time.perf_counter() - t
    # find a pyamg tolerance that meets the true relative residual on the first tick
    ptol = tol
    for _ in range(6):
        x = ml.solve(B[:, 0], tol=ptol, accel="cg", maxiter=2000)
        if true_res(A, B[:, 0], x) <= tol:
            break
        ptol /= 4
    cold, warm, res, res_warm, iters = [], [], 0.0, 0.0, []
    x_prev = None
    for k in range(B.shape[1]):
        b = np.ascontiguousarray(B[:, k])
        r = []
        t = time.perf_counter()
        x = ml.solve(b, tol=ptol, accel="cg", maxiter=2000, residuals=r)
        cold.append(time.perf_counter() - t)
        iters.append(len(r) - 1)
        res = max(res, true_res(A, b, x))
        if x_prev is not None:
            t = time.perf_counter()
            xw = ml.solve(b, x0=x_prev, tol=ptol, accel="cg", maxiter=2000)
            warm.append(time.perf_counter() - t)
            res_warm = max(res_warm, true_res(A, b, xw))
        x_prev = x
    return {
        "name": name,
        "setup_s": setup,
        "per_solve_s": median(cold),
        "per_solve_warm_s": median(warm),
        "iterations": int(statistics.median(iters)),
        "residual": res,
        "residual_warm": res_warm,
        "pyamg_tol": ptol,
        "levels": len(ml.levels),
    }


def bench_lu(A, B, tol):
    n = A.shape[0]
    ncomp, labels = csgraph.connected_components(A, directed=False)
    first = np.full(ncomp, -1)
    for i in range(n):  # first node of each component is grounded
        if first[labels[i]] < 0:
            first[labels[i]] = i
    keep = np.ones(n, dtype=bool)
    keep[first] = False
    idx = np.flatnonzero(keep)
    Ar = A.tocsr()[idx][:, idx].tocsc()
    t = time.perf_counter()
    lu = sla.splu(Ar)
    setup = time.perf_counter() - t
    times, res = [], 0.0
    for k in range(B.shape[1]):
        b = B[:, k]
        t = time.perf_counter()
        xr = lu.solve(b[idx])
        times.append(time.perf_counter() - t)
        x = np.zeros(n)
        x[idx] = xr
        res = max(res, true_res(A, b, x))
    return {
        "name": "scipy splu (reused)",
        "setup_s": setup,
        "per_solve_s": median(times),
        "residual": res,
        "factor_nnz": int(lu.L.nnz + lu.U.nnz),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default="256,256")
    ap.add_argument("--obstacles", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tolerance", type=float, default=1e-8)
    ap.add_argument("--ticks", type=int, default=20, help="ticks solved by pyamg and scipy")
    ap.add_argument("--neuropilot-ticks", type=int, default=200)
    ap.add_argument("--solver", default="auto", help="neuropilot solver")
    ap.add_argument("--no-lu", action="store_true", help="skip scipy's LU (slow to factor in 3-D and up)")
    ap.add_argument("--binary", default=os.path.join(os.path.dirname(__file__), "..", "target", "release", "neuropilot"))
    args = ap.parse_args()
    common = ["--cells", args.cells, "--obstacles", str(args.obstacles), "--seed", str(args.seed)]

    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "lap.mtx")
        subprocess.run([args.binary, "export", "laplacian", *common, "--out", out, "--ticks", str(args.ticks)],
                       check=True, stdout=subprocess.DEVNULL)
        A = sp.csr_matrix(scipy.io.mmread(out))
        B = np.asarray(scipy.io.mmread(os.path.join(d, "lap.rhs.mtx")))
    # The right-hand side lives on the largest component (start and target are drawn there); on every
    # other component the equilibrium is 0. pyamg's CG breaks down ("indefinite") on the full
    # multi-component singular system (isolated cells are zero rows), so python solves the largest
    # component's system alone: the same equations, minus identically-zero blocks.
    ncomp, labels = csgraph.connected_components(A, directed=False)
    big = np.bincount(labels).argmax()
    live = np.flatnonzero(labels == big)
    isolated = A.shape[0] - live.size
    assert np.abs(B[labels != big, :]).max(initial=0.0) == 0.0
    A = A[live][:, live].tocsr()
    B = B[live, :]

    results = {
        "problem": {"cells": args.cells, "obstacles": args.obstacles, "seed": args.seed,
                    "active": A.shape[0] + isolated, "outside_largest_component": isolated, "nnz": int(A.nnz), "tolerance": args.tolerance,
                    "ticks_python": args.ticks},
        "versions": {"numpy": np.__version__, "scipy": scipy.__version__, "pyamg": pyamg.__version__},
        "machine": {"cpus": os.cpu_count(), "uname": " ".join(os.uname())},
    }
    results["pyamg_rs"] = bench_amg("pyamg Ruge-Stueben + CG", pyamg.ruge_stuben_solver, A, B, args.tolerance)
    results["pyamg_sa"] = bench_amg("pyamg smoothed aggregation + CG", pyamg.smoothed_aggregation_solver, A, B,
                                    args.tolerance)
    if not args.no_lu:
        results["scipy_lu"] = bench_lu(A, B, args.tolerance)

    np_run = subprocess.run([args.binary, "bench", "solve", *common, "--solver", args.solver,
                             "--ticks", str(args.neuropilot_ticks), "--tolerance", str(args.tolerance)],
                            check=True, capture_output=True, text=True)
    npr = json.loads(np_run.stdout)
    results["neuropilot"] = npr
    tick = npr["per_tick_s"]
    ratios = {
        "pyamg_rs_cold_over_neuropilot": results["pyamg_rs"]["per_solve_s"] / tick,
        "pyamg_rs_warm_over_neuropilot": results["pyamg_rs"]["per_solve_warm_s"] / tick,
        "pyamg_sa_cold_over_neuropilot": results["pyamg_sa"]["per_solve_s"] / tick,
        "pyamg_sa_warm_over_neuropilot": results["pyamg_sa"]["per_solve_warm_s"] / tick,
    }
    if "scipy_lu" in results:
        ratios["scipy_lu_over_neuropilot"] = results["scipy_lu"]["per_solve_s"] / tick
    results["ratios"] = ratios
    print(json.dumps(results, indent=1))

    rows = [(results[k]["name"], results[k]["setup_s"], results[k]["per_solve_s"], results[k]["residual"])
            for k in ("pyamg_rs", "pyamg_sa", "scipy_lu") if k in results]
    rows.append((f"neuropilot {npr['solver']}", npr["setup_s"], tick, npr["residual"]))
    print(f"\n{'solver':36} {'setup s':>10} {'per tick s':>12} {'residual':>10} {'ratio':>9}", file=sys.stderr)
    for name, s, t, r in rows:
        print(f"{name:36} {s:10.4f} {t:12.6f} {r:10.1e} {t / tick:9.1f}x", file=sys.stderr)


if __name__ == "__main__":
    main()
