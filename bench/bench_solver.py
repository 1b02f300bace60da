"""Median solve times of the stance and flight problems, and closed-form throughput.

Run: ``python bench/bench_solver.py [--repeats N]``. Prints medians over repeats and the
ratio of each collocation solve to solve_bvp on the same problem in the same run (this
machine is noisy, so only same-run ratios compare), and the constrained stance solve
(``trajlib.solve_constrained``, the ``constrained`` extra) beside the unconstrained one.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np

import trajlib as tl

TOL = 1e-6
RHO_U = 1e4  # 1/s², the library's default effort weight
# A grid point of the `large` preset whose unconstrained plan slips (friction margin -0.75).
SLIP_INPUTS = {"gamma": 0.04, "dx": 0.55, "dl": -2.5125, "gait_dx": 0.5, "gait_apex": 0.8}
TIGHT_TORQUE = 2.0  # N·m: a hip-torque limit that binds at SLIP_INPUTS (peak 2.6 N·m)
CLOSED_FORM_SETS = 1_000_000


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def stance_cases(params, boundary):
    att = tl.AttitudeTarget(psi_T=-0.002, dpsi_T=0.0)
    for free in (False, True):
        for rho_u in (0.0, RHO_U):
            for attitude in (None, att):
                T = None if free else 0.26
                yield (
                    f"stance {'free' if free else 'fixed'} T, rho_u={rho_u:g}"
                    f"{', attitude' if attitude else ''}",
                    tl.StanceProblem(
                        boundary, params, tl.StanceCost(rho_u=rho_u), T=T, attitude=attitude
                    ),
                )


def constrained_cases(params, boundary):
    """(name, problem) of the constrained benchmark: nothing binds, friction, torque."""
    cost = tl.StanceCost(rho_u=RHO_U)
    yield "nominal, nothing binds", tl.StanceProblem(boundary, params, cost)
    slip = tl.problem_from_inputs(SLIP_INPUTS, params, cost, "consistent", False)
    yield "large-preset point, friction binds", slip
    torque = replace(slip, params=replace(params, tau_max=TIGHT_TORQUE))
    yield f"same, tau_max = {TIGHT_TORQUE:g} N*m binds too", torque


def bench_constrained(params, boundary, options, repeats: int) -> None:
    """Median constrained solve beside the unconstrained one, same problems, same run."""
    try:
        import casadi  # noqa: F401
    except ImportError:
        print("constrained: skipped (casadi is not installed: the `constrained` extra)")
        return
    print(
        f"{'constrained stance, free T, rho_u=1e4':48s} {'unconstr.':>10s} {'seeded':>10s} "
        f"{'total':>10s} {'ratio':>7s}"
    )
    for name, pr in constrained_cases(params, boundary):
        u = tl.solve_stance(pr, options)
        c = tl.solve_constrained(pr, warm_start=u)  # also builds and caches the NLP
        if not c.success:
            print(f"{name:48s} {c.outcome.name}: {c.message}")
            continue
        t_u = median_time(lambda pr=pr: tl.solve_stance(pr, options), repeats)
        t_s = median_time(lambda pr=pr, u=u: tl.solve_constrained(pr, warm_start=u), repeats)
        t_c = median_time(lambda pr=pr: tl.solve_constrained(pr), repeats)
        active = ", ".join(c.active) or "none"
        print(
            f"{name:48s} {1e3 * t_u:10.1f} {1e3 * t_s:10.1f} {1e3 * t_c:10.1f} "
            f"{t_c / t_u:7.1f}   active: {active}, refinements {c.refinements}"
        )
    print("total = solve_constrained(problem), its own unconstrained warm start included;")
    print("seeded = given the unconstrained solution; ratio = total / unconstrained")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    params = tl.HopperParams()
    boundary = tl.stance_boundary(tl.nominal_touchdown(params), params)
    tl.default_rho_t(params)  # warm the cache
    colloc = tl.SolverOptions(tol=TOL)
    scipy_bvp = tl.SolverOptions(tol=TOL, method="solve_bvp")
    print(f"tol {TOL:g}, medians of {args.repeats} repeats (ms)")
    print(f"{'problem':48s} {'collocation':>12s} {'solve_bvp':>10s} {'ratio':>7s}")
    for name, pr in stance_cases(params, boundary):
        a = tl.solve_stance(pr, colloc)
        if not a.success:
            print(f"{name:48s} FAILED: {a.message}")
            continue
        t_c = median_time(lambda pr=pr: tl.solve_stance(pr, colloc), args.repeats)
        t_b = median_time(lambda pr=pr: tl.solve_stance(pr, scipy_bvp), max(3, args.repeats // 2))
        star = "*" if a.method != "collocation" else " "
        print(f"{name:48s} {1e3 * t_c:10.1f}{star}  {1e3 * t_b:10.1f} {t_b / t_c:7.1f}")
    # Warm start: a neighbouring touchdown, as in the library's in-shard continuation.
    pr = tl.StanceProblem(boundary, params, tl.StanceCost(rho_u=RHO_U))
    seed = tl.solve_stance(pr, colloc)
    near = replace(pr, boundary=tl.stance_boundary(tl.TouchdownState(0.095, 0.42, -2.45), params))
    t_w = median_time(lambda: tl.solve_stance(near, colloc, warm_start=seed), args.repeats)
    t_cold = median_time(lambda: tl.solve_stance(near, colloc), args.repeats)
    name = "stance free T, rho_u=1e4, warm-started"
    print(f"{name:48s} {1e3 * t_w:10.1f}   (cold {1e3 * t_cold:.1f}, ratio {t_cold / t_w:.1f})")
    bench_constrained(params, boundary, colloc, args.repeats)
    # Flight: the paper's 6-ODE BVP against the closed form.
    lo = tl.LiftoffState(gamma=-0.089, dgamma=-0.364, dx=0.4, dy=2.43)
    plan = tl.plan_flight(lo, 0.089, params)
    start, end = [lo.gamma, lo.dgamma, 0.0], [0.089, plan.dgamma_td, 0.0]
    t_fb = median_time(
        lambda: tl.solve_flight_bvp(start, end, plan.duration, tol=TOL), args.repeats
    )
    t_fc = median_time(lambda: tl.plan_flight(lo, 0.089, params), args.repeats)
    name = "flight: solve_bvp / closed-form plan_flight"
    print(f"{name:48s} {1e3 * t_fb:10.2f}   {1e3 * t_fc:10.3f} {t_fb / t_fc:7.1f}")
    # Vectorised closed form.
    rng = np.random.default_rng(0)
    start = rng.normal(size=(3, CLOSED_FORM_SETS))
    end = rng.normal(size=(3, CLOSED_FORM_SETS))
    T = rng.uniform(0.1, 0.5, CLOSED_FORM_SETS)
    t_v = median_time(lambda: tl.quintic_coefficients(start, end, T), args.repeats)
    rate = CLOSED_FORM_SETS / t_v
    print(f"closed-form quintic coefficients: {rate:.3g} sets/s ({CLOSED_FORM_SETS:g} per call)")
    print("* the attitude-augmented problem runs on solve_bvp under either method (docs/solver.md)")


if __name__ == "__main__":
    main()
