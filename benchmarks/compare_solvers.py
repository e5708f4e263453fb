"""tracktune's solvers against CasADi + IPOPT and crocoddyl, interleaved in one process.

Tracking: the inclined bell (evenly spaced in its abscissa, as the shared reference problems),
dt 0.1 s, initial offset (0.3, -0.3, 0.3), the reference weights, started from the nominal
controls, both models, N = 100, 500, 1000, 2000. Every method runs to a local optimum
(tracktune: max |dJ/dU| <= 1e-6; IPOPT: tol 1e-8, exact Hessian, multiple shooting);
the table checks they reach the same cost. tracktune's backends: `numba` (compiled sequential
recursions), `parallel` (plain numpy, every pass vectorized over the horizon: what the core
install uses) and `numpy` (sequential, the reference). Regulation: crocoddyl's own `ActionModelUnicycle`
problem (x0 = [-1, -1, 1], cost weights [10, 1], dt 0.1) against tracktune on the identical
problem (checked to reach the same cost to 1e-8; crocoddyl's SolverDDP is compared with
both tracktune variants). Per-waypoint LQR: the batched doubling
DARE against scipy's DARE one waypoint at a time.

Times are medians of --repeat runs after a warm-up; "x IPOPT" / "x crocoddyl" / "x scipy"
are ratios to the baseline measured in the same run (below 1 is faster); on the tracking cases
IPOPT is timed before and after tracktune's rows and its median over both is the baseline (the
machine's speed drifts). `--init lqr` starts iLQR from the per-waypoint LQR closed loop, whose
solve is then part of the time; `--sections` and `--backends` run part of the table. The core
install's rows: the `parallel` rows (numba switched off for them), or exactly, the same command in
a venv without the fast extra.

    pip install -e '.[fast,bench]' && python benchmarks/compare_solvers.py [--repeat 5] [--sizes 100 500 1000 2000]
    python benchmarks/compare_solvers.py --sections tracking --backends parallel --init lqr
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.append(str(Path(__file__).resolve().parent))  # latency.py

import paths  # noqa: E402
from solvers import ILQROptions, TrackingProblem, cost_gradient, fast, get_model, ilqr, linearize  # noqa: E402
from solvers.lqr import per_waypoint_gains  # noqa: E402

WEIGHTS = {
    "unicycle3": ([10, 10, 1], [0.1, 0.1], [100, 100, 10]),
    "diffdrive7": ([10, 10, 1, 0.5, 0.5, 0.1, 0.1], [0.1, 0.1], [100, 100, 10, 0.5, 0.5, 0.1, 0.1]),
}


def tracking_problem(model_name: str, N: int) -> TrackingProblem:
    model = get_model(model_name)
    kin = paths.kinematics(paths.waypoints("bell", N, spacing="parameter"), 0.1)
    r, ur = model.lift_reference(kin.positions, kin.headings, kin.speeds, kin.turn_rates)
    x0 = r[0].copy()
    x0[:3] += [0.3, -0.3, 0.3]
    q, rr, qf = WEIGHTS[model_name]
    return TrackingProblem(model, 0.1, r, ur, np.diag(q), np.diag(rr), np.diag(qf), x0)


def regulation_problem(T: int) -> TrackingProblem:
    """crocoddyl's unicycle regulation: cost 1/2 |10 x|^2 + 1/2 |u|^2 per node, 1/2 |10 x|^2 at the end."""
    model = get_model("unicycle3")
    return TrackingProblem(
        model,
        0.1,
        np.zeros((T + 1, 3)),
        np.zeros((T, 2)),
        100 * np.eye(3),
        np.eye(2),
        100 * np.eye(3),
        np.array([-1.0, -1.0, 1.0]),
    )


SECTIONS = ("tracking", "box", "regulation", "lqr", "latency")


def timed_runs(run, repeat: int):
    """The times of `repeat` runs after a warm-up (and numba compilation), and the last result."""
    run()
    times, out = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - start)
    return times, out


def timed(run, repeat: int):
    """Median time of `repeat` runs after a warm-up, and the last result."""
    times, out = timed_runs(run, repeat)
    return statistics.median(times), out


def timed_ilqr(problem: TrackingProblem, repeat: int, **options):
    """Median time and result of iLQR (from the nominal controls unless `init` says otherwise;
    the per-waypoint LQR start is computed inside the timed solve) to max |dJ/dU| <= 1e-6, every
    rollout on the backend named in `options` (the numpy ones: as in the core install)."""
    options = {"init": "nominal", **options}
    o = ILQROptions(tolerance=0.0, gradient_tolerance=1e-6, max_iterations=3000, **options)
    return timed(lambda: ilqr(problem, options=o), repeat)


def optimum(J: float, J_baseline: float) -> str:
    return "same optimum" if abs(J - J_baseline) <= 1e-6 * J_baseline else "OTHER optimum"


# ---- baselines ----------------------------------------------------------------------------------


def ipopt_solver(problem: TrackingProblem, control_limits: np.ndarray | None = None):
    """A CasADi multiple-shooting NLP of the identical problem (with `|u| <= control_limits`
    as bounds when given); returns run() -> (J, iterations)."""
    import casadi as ca

    n, m, N, dt = problem.model.n, problem.model.m, problem.N, problem.dt
    X, U = ca.SX.sym("X", n, N), ca.SX.sym("U", m, N - 1)

    def f(x, u):
        v, w = (x[3], x[4]) if n == 7 else (u[0], u[1])
        nxt = [x[0] + v * ca.cos(x[2]) * dt, x[1] + v * ca.sin(x[2]) * dt, x[2] + w * dt]
        if n == 7:
            nxt += [u[0], u[1], u[0] - x[3], u[1] - x[4]]
        return ca.vertcat(*nxt)

    Q, R, Qf = (ca.DM(W) for W in (problem.Q, problem.R, problem.Qf))
    J = 0
    constraints = [X[:, 0] - ca.DM(problem.x0)]
    for k in range(N - 1):
        dx, du = X[:, k] - ca.DM(problem.r[k]), U[:, k] - ca.DM(problem.ur[k])
        J += 0.5 * (ca.mtimes([dx.T, Q, dx]) + ca.mtimes([du.T, R, du]))
        constraints.append(X[:, k + 1] - f(X[:, k], U[:, k]))
    dx = X[:, N - 1] - ca.DM(problem.r[-1])
    J += 0.5 * ca.mtimes([dx.T, Qf, dx])
    nlp = {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": ca.vertcat(*constraints)}
    solver = ca.nlpsol(
        "ipopt", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-8, "ipopt.sb": "yes"}
    )
    from solvers import rollout

    U0 = problem.ur if control_limits is None else np.clip(problem.ur, -control_limits, control_limits)
    X0 = rollout(problem, U0)
    guess = np.concatenate([X0.ravel(), U0.ravel()])
    zero = np.zeros(n * N)
    bound = np.full(m, np.inf) if control_limits is None else np.asarray(control_limits, dtype=float)
    lbx = np.concatenate([np.full(n * N, -np.inf), np.tile(-bound, N - 1)])
    ubx = np.concatenate([np.full(n * N, np.inf), np.tile(bound, N - 1)])

    def run():
        sol = solver(x0=guess, lbg=zero, ubg=zero, lbx=lbx, ubx=ubx)
        return float(sol["f"]), int(solver.stats()["iter_count"])

    return run


def crocoddyl_regulation(T: int):
    import crocoddyl

    model = crocoddyl.ActionModelUnicycle()
    problem = crocoddyl.ShootingProblem(np.array([-1.0, -1.0, 1.0]), [model] * T, model)

    def run():
        solver = crocoddyl.SolverDDP(problem)
        solver.solve([], [], 500)
        return float(solver.cost), int(solver.iter)

    return run


# ---- the table ----------------------------------------------------------------------------------


def row(case: str, method: str, seconds: float, J: float, iterations, baseline: float | None, note: str = ""):
    ratio = f"{seconds / baseline:.2f}" if baseline else "1.00" if baseline is None else "-"
    print(f"| {case} | {method} | {iterations} | {1e3 * seconds:.2f} | {ratio} | {J:.10g} | {note} |", flush=True)


def ilqr_row(case: str, problem: TrackingProblem, repeat: int, baseline: float | None, note, **options) -> None:
    """Time tracktune's iLQR with `options` (`timed_ilqr`) and print its row; `note(result)`."""
    seconds, result = timed_ilqr(problem, repeat, **options)
    limited = "box-" if options.get("control_limits") else ""
    method = f"tracktune {limited}{'DDP' if options.get('ddp') else 'iLQR'} ({options['backend']})"
    row(case, method, seconds, result.cost, result.iterations, baseline, note(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 500, 1000, 2000])
    parser.add_argument("--regulation", type=int, nargs="*", default=[100, 1000, 5000])
    parser.add_argument(
        "--latency",
        type=int,
        nargs="*",
        default=[500, 2000],
        help="waypoint counts for the dashboard's change-to-scene latency (none: skip)",
    )
    parser.add_argument(
        "--sections",
        nargs="+",
        choices=SECTIONS,
        default=list(SECTIONS),
        help="which parts of the table to run (default: all)",
    )
    parser.add_argument(
        "--backends",
        nargs="+",
        choices=["numba", "parallel", "numpy"],
        help="tracktune backends to time (default: numba when installed, parallel, numpy)",
    )
    parser.add_argument(
        "--init",
        choices=["nominal", "lqr", "best"],
        default="nominal",
        help="iLQR's start on the tracking cases: nominal controls (default), the per-waypoint LQR closed loop "
        "(its solve included in the time) or both",
    )
    parser.add_argument("--no-gauss-newton", action="store_true", help="time DDP only on the tracking cases")
    args = parser.parse_args()
    try:
        import casadi  # noqa: F401
    except ImportError:
        sys.exit("casadi is needed: pip install -e '.[bench]'")
    try:
        import crocoddyl  # noqa: F401

        have_crocoddyl = True
    except ImportError:
        have_crocoddyl = False
    backends = args.backends or (["numba"] if fast.AVAILABLE else []) + ["parallel", "numpy"]
    if "numba" in backends and not fast.AVAILABLE:
        sys.exit("--backends numba needs the fast extra: pip install -e '.[fast]'")
    if fast.AVAILABLE:
        fast.preload()  # kernels loaded before any timing, as in `tracktune serve`
    print(
        f"numba backend: {'yes' if fast.AVAILABLE else 'no (pip install -e .[fast])'}; "
        f"crocoddyl: {'yes' if have_crocoddyl else 'no'}\n"
    )
    print("| case | method | iterations | time ms | x baseline | J | note |")
    print("|---|---|---:|---:|---:|---:|---|")
    for model_name in ("unicycle3", "diffdrive7") if "tracking" in args.sections else ():
        for N in args.sizes:
            problem = tracking_problem(model_name, N)
            case = f"track {model_name} N={N}" + ("" if args.init == "nominal" else f", init {args.init}")
            ipopt = ipopt_solver(problem)
            first, (J_ipopt, it_ipopt) = timed_runs(ipopt, args.repeat)
            rows = []  # printed once IPOPT has been timed again after them (the machine drifts)
            for backend in backends:
                for ddp in (True,) if args.no_gauss_newton else (True, False):
                    if backend == "numpy" and (N > 500 or not ddp):
                        continue  # minutes per run; the numba rows are the same algorithm (tests/test_fast.py)
                    repeat = args.repeat if backend == "numba" or (backend == "parallel" and ddp) else 1
                    seconds, result = timed_ilqr(problem, repeat, ddp=ddp, backend=backend, init=args.init)
                    gradient = np.abs(cost_gradient(problem, result.plan_controls)).max()
                    method = f"tracktune {'DDP' if ddp else 'iLQR'} ({backend})"
                    rows.append((method, seconds, result, f"max abs dJ/dU {gradient:.1e}"))
            again, _ = timed_runs(ipopt, args.repeat)
            t_ipopt = statistics.median(first + again)
            row(case, "CasADi+IPOPT (baseline, median before and after)", t_ipopt, J_ipopt, it_ipopt, None)
            for method, seconds, result, note in rows:
                note = f"{note}, {optimum(result.cost, J_ipopt)}"
                row(case, method, seconds, result.cost, result.iterations, t_ipopt, note)
    for model_name in ("unicycle3", "diffdrive7") if "box" in args.sections else ():
        for N in args.sizes[:2]:
            problem = tracking_problem(model_name, N)
            limits = np.array([1.05 * problem.ur[:, 0].max(), 0.6 * np.abs(problem.ur[:, 1]).max()])
            case = f"track {model_name} N={N}, |v| <= {limits[0]:.3g}, |omega| <= {limits[1]:.3g}"
            t_ipopt, (J_ipopt, it_ipopt) = timed(ipopt_solver(problem, limits), args.repeat)
            row(case, "CasADi+IPOPT, bounds (baseline)", t_ipopt, J_ipopt, it_ipopt, None)
            for backend, ddp in [(b, d) for b in backends if b != "parallel" for d in (True, False)]:
                ilqr_row(
                    case,
                    problem,
                    args.repeat if backend == "numba" else 1,  # numpy: seconds per run
                    t_ipopt,
                    lambda r, J=J_ipopt: f"projected gradient {r.stats.ilqr.gradient_norm:.1e}, {optimum(r.cost, J)}",
                    ddp=ddp,
                    backend=backend,
                    control_limits=tuple(limits),
                )
    for T in args.regulation if "regulation" in args.sections else ():
        problem = regulation_problem(T)
        case = f"regulation unicycle T={T}"
        baseline = None
        if have_crocoddyl:
            baseline, (J_c, it_c) = timed(crocoddyl_regulation(T), args.repeat)
            row(case, "crocoddyl DDP, C++ (baseline)", baseline, J_c, it_c, None)
        for backend in backends:
            for ddp in (False, True):
                if backend == "numpy" and (T > 1000 or ddp):
                    continue
                ilqr_row(
                    case,
                    problem,
                    args.repeat,
                    baseline,
                    (lambda r, J=J_c: f"(J - J_crocoddyl)/J = {(r.cost - J) / J:.1e}") if have_crocoddyl else str,
                    ddp=ddp,
                    backend=backend,
                )
    for N in args.sizes[:1] + [1000] + args.sizes[-1:] if "lqr" in args.sections else ():
        problem = tracking_problem("diffdrive7", N)
        A, B = linearize(problem, problem.r, problem.ur)
        case = f"per-waypoint LQR gains diffdrive7 N={N}"
        t_scipy, _ = timed(
            lambda A=A, B=B, p=problem: [scipy.linalg.solve_discrete_are(A[k], B[k], p.Q, p.R) for k in range(len(A))],
            max(1, args.repeat // 2),
        )
        row(case, "scipy DARE one by one (baseline)", t_scipy, float("nan"), "-", None)
        t_batch, (K, undefined) = timed(lambda A=A, B=B, p=problem: per_waypoint_gains(A, B, p.Q, p.R), args.repeat)
        row(case, "tracktune batched doubling", t_batch, float("nan"), "-", t_scipy, f"{len(undefined)} undefined")

    if args.latency and "latency" in args.sections:
        from latency import measure  # benchmarks/latency.py: a dashboard on a local viser server

        base = None
        for core in ([False] if fast.AVAILABLE else []) + [True]:
            install = "core install (numpy: parallel passes)" if core else "with numba"
            for N in args.latency:
                r = measure(N, changes=10, core=core)
                first = base is None
                base = base or r["median_ms"] / 1e3
                row(
                    f"dashboard slider change -> scene, N={N}",
                    f"{install}: p95 {r['p95_ms']:.1f} ms, {r['iterations']:.0f} its",
                    r["median_ms"] / 1e3,
                    float("nan"),
                    "-",
                    None if first else base,
                    "median; x first row",
                )


if __name__ == "__main__":
    main()
