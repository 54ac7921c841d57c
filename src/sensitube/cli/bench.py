"""``sensitube bench``: timings on the Tilthex in the paper's setting (Sect. V-A(1)).

22 uncertain parameters and 3 initial positions (:func:`tilthex.physical_uncertainty`),
the first rest-to-rest case of ``sensitube validate``, ``T = 3 s``, ``dt = 0.01 s``,
RK4. It reports (``--json`` prints exactly these keys):

``propagate_tubes_ms``
    Median over ``--runs`` (>= 30, after one warm-up) of :meth:`ClosedLoopSystem.propagate`
    of the 25 uncertain columns plus the state and input tubes
    (:meth:`Uncertainty.state_tubes`, :meth:`Uncertainty.input_tubes`). The reference is
    evaluated at the RK4 stage times once, before the clock, as a planner or an MPC
    holds it (:meth:`ClosedLoopSystem.reference_stages`).
``build_s``
    The one-time cost left out above: building the system and its first propagation
    and simulation (compiling the kernels, or loading them from the cache).
``monte_carlo_1500_s``
    Median wall time of 3 campaigns (after a warm-up) of 1500 perturbed nonlinear
    simulations (:func:`sensitube.core.campaign.simulate_batches`, in-process).
``plan_solve_s``
    The robust trajectory optimisation's solve time
    (:func:`sensitube.studies.plan.benchmark_solve`), ``null`` when that is not available
    or with ``--no-plan``.
``robots``
    For each other robot (:data:`OTHER_ROBOTS`, :func:`sensitube.robots.get_robot`) on its
    first default validation case with its uncertainty preset, ``T = 3 s``,
    ``dt = 0.01 s``: ``propagate_tubes_ms`` as above (median of ``--runs``),
    ``n_uncertain`` (its tracked columns) and ``build_s``; ``null`` with ``--no-robots``.
    The UR5's first build compiles a large kernel (minutes, then cached).
``machine``
    CPU, cores, versions, compiler, SIMD width, how the engine evaluated, and the date.

Timings are wall-clock on a shared machine: medians, never a pass/fail criterion.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

#: The keys of ``--json``, in order.
KEYS = ("propagate_tubes_ms", "build_s", "monte_carlo_1500_s", "plan_solve_s", "robots",
        "machine")
#: The robots besides the Tilthex whose propagation ``robots`` times.
OTHER_ROBOTS = ("quadrotor", "ur5")
DURATION, DT, SAMPLES, SEED = 3.0, 0.01, 1500, 2024


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--runs", type=int, default=100, metavar="N",
                        help="timed propagations for the median (>= 30, default 100)")
    parser.add_argument("--no-plan", action="store_true",
                        help="skip the robust trajectory optimisation (tens of seconds)")
    parser.add_argument("--no-robots", action="store_true",
                        help="skip the quadrotor and UR5 timings (the UR5's first kernel "
                             "build takes minutes)")


def median(function, runs: int) -> float:
    """Median wall time (s) of ``runs`` calls of ``function`` after one warm-up call."""
    function()  # warm-up
    times = []
    for _ in range(runs):
        began = time.perf_counter()
        function()
        times.append(time.perf_counter() - began)
    return float(np.median(times))


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine(system) -> dict:
    """What the figures were measured on."""
    import casadi

    from .. import __version__
    from .._engine import codegen as _codegen

    info = {
        "cpu": _cpu(), "cores": os.cpu_count(), "platform": platform.platform(),
        "python": platform.python_version(), "numpy": np.__version__,
        "casadi": casadi.__version__, "sensitube": __version__,
        "evaluation": "generated C kernels" if system.uses_kernels else "CasADi virtual machine",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if hasattr(os, "getloadavg"):  # other work on the machine: context for the timings
        info["load_average_1min"] = round(os.getloadavg()[0], 2)
    if system.uses_kernels:
        compiler = _codegen.find_compiler()
        version = subprocess.run([*compiler, "--version"], capture_output=True, text=True)
        info.update(compiler=(version.stdout.splitlines() or [" ".join(compiler)])[0],
                    flags=" ".join(_codegen._kernel_flags()), simd_lanes=_codegen.lanes(),
                    simulation_threads=_codegen._threads(None))
    return info


def _plan_solve_s(skip: bool) -> tuple[float | None, str]:
    if skip:
        return None, "skipped (--no-plan)"
    try:
        from ..studies.plan import benchmark_solve
    except ImportError as error:
        return None, f"not available ({error})"
    from .plan import SCHEMA
    from .scenario import resolve

    result = benchmark_solve(resolve({}, SCHEMA, "<benchmark>"))
    state = "converged" if result.get("converged") else "did not converge"
    return float(result["solve_time_s"]), (f"{state} in {result.get('iterations')} iterations, "
                                           f"setup {result.get('setup_s', float('nan')):.2f} s")


def _robot_figures(name: str, runs: int) -> dict:
    """``propagate_tubes_ms``, ``n_uncertain`` and ``build_s`` of one robot (see above)."""
    from ..robots import get_robot

    began = time.perf_counter()
    robot = get_robot(name)
    system = robot.make_system()
    case = robot.default_cases[0]
    uncertainty = robot.uncertainty()
    p, q0 = robot.nominal_parameters(), robot.initial_state(case["start"])
    n_steps = int(round(DURATION / DT))
    stages = system.reference_stages(robot.reference(case["start"], case["goal"], DURATION),
                                     DT, n_steps)
    columns = dict(parameters=uncertainty.parameter_bounds > 0,
                   initial_states=uncertainty.initial_state_bounds > 0)

    def propagate_and_tubes():
        nominal = system.propagate(q0, p, stages, DT, n_steps, **columns)
        return uncertainty.state_tubes(nominal), uncertainty.input_tubes(nominal)

    propagate_and_tubes()
    build_s = time.perf_counter() - began
    return {"propagate_tubes_ms": 1e3 * median(propagate_and_tubes, runs),
            "n_uncertain": int(np.count_nonzero(uncertainty.semi_axes)), "build_s": build_s}


def measure(runs: int = 100, plan: bool = True, robots: bool = True) -> tuple[dict, dict]:
    """``(figures, notes)``: the figures with exactly :data:`KEYS`, and remarks on them."""
    from ..core.campaign import Perturbations, simulate_batches
    from ..robots.tilthex.reference import rest_to_rest
    from ..robots.tilthex import model as tilthex
    from .validate import DEFAULT_CASES

    case = DEFAULT_CASES[0]
    n_steps = int(round(DURATION / DT))
    began = time.perf_counter()
    system = tilthex.make_system()
    uncertainty = tilthex.physical_uncertainty()
    p = tilthex.nominal_parameters()
    q0 = tilthex.hover_state(case["start"][:3], case["start"][3:])
    reference = rest_to_rest(case["start"], case["goal"], DURATION)
    stages = system.reference_stages(reference, DT, n_steps)
    columns = dict(parameters=uncertainty.parameter_bounds > 0,
                   initial_states=uncertainty.initial_state_bounds > 0)
    system.propagate(q0, p, stages, DT, n_steps, **columns)
    system.simulate(q0, p, stages, DT, n_steps)
    build_s = time.perf_counter() - began

    def propagate_and_tubes():
        nominal = system.propagate(q0, p, stages, DT, n_steps, **columns)
        return uncertainty.state_tubes(nominal), uncertainty.input_tubes(nominal)

    propagate_tubes_ms = 1e3 * median(propagate_and_tubes, runs)
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(SEED), SAMPLES)
    perturbations = Perturbations.around(q0, p, d_q0, d_p)
    monte_carlo_s = median(lambda: simulate_batches(system, perturbations, stages, DT, n_steps),
                            3)
    plan_solve_s, plan_note = _plan_solve_s(not plan)
    others = {name: _robot_figures(name, runs) for name in OTHER_ROBOTS} if robots else None
    figures = dict(propagate_tubes_ms=propagate_tubes_ms, build_s=build_s,
                   monte_carlo_1500_s=monte_carlo_s, plan_solve_s=plan_solve_s,
                   robots=others, machine=machine(system))
    notes = {"propagate_tubes_ms": f"median of {runs} runs, 25 tracked columns",
             "monte_carlo_1500_s": "median of 3 campaigns", "plan_solve_s": plan_note}
    return {key: figures[key] for key in KEYS}, notes


def run(args: argparse.Namespace) -> int:
    if args.runs < 30:
        raise ValueError(f"--runs must be >= 30 (a median of at least 30 runs), got {args.runs}")
    figures, notes = measure(args.runs, plan=not args.no_plan, robots=not args.no_robots)
    if args.json:
        json.dump(figures, sys.stdout, indent=2)
        print()
        return 0
    for key in KEYS[:-2]:
        value = figures[key]
        text = "null" if value is None else f"{value:.4g}"
        note = notes.get(key, "")
        print(f"{key:20s} {text:>10s}   {note}")
    for name, values in (figures["robots"] or {}).items():
        print(f"{name + ' propagate_tubes_ms':20s} {values['propagate_tubes_ms']:>10.4g}   "
              f"{values['n_uncertain']} tracked columns, build {values['build_s']:.3g} s")
    for key, value in figures["machine"].items():
        print(f"  {key}: {value}")
    return 0
