"""``sensitube bench``: timings on the Tilthex in the paper's setting (Sect. V-A(1)).

22 uncertain parameters and 3 initial positions (:func:`tilthex.physical_uncertainty`),
the first rest-to-rest case of ``sensitube validate``, ``T = 3 s``, ``dt = 0.01 s``,
RK4. It reports (``--json`` prints exactly these keys):

``propagate_tubes_ms``
    Median over ``--runs`` (>= 30, after one warm-up) of :meth:`ClosedLoopSystem.tubes`:
    the propagation of the 25 uncertain columns with the state and input tubes reduced
    inside the kernel, its column blocks in two halves on two threads (the caller's and
    a helper, when there are two CPUs). The reference is evaluated at the RK4 stage
    times once, before the clock, as a planner or an MPC holds it
    (:meth:`ClosedLoopSystem.reference_stages`).
``propagate_tubes_one_thread_ms``
    The same with ``threads=1``: the whole run on the caller's thread.
``propagate_tubes_order2_ms``
    :meth:`ClosedLoopSystem.tubes` with ``order=2``: the second-order sensitivities of
    the 25 columns (the variational loop of :mod:`sensitube.core.second_order` through
    its kernel) and the second-order state and input tubes; median of
    :data:`ORDER2_RUNS` calls. Compare it with ``casadi_c_propagate_ms`` of the same run
    (``--baselines``). Its first build compiles for about a minute and a half.
``propagate_then_tubes_ms``
    The same figure the two-step way: :meth:`ClosedLoopSystem.propagate` (all
    sensitivities stored), then :meth:`Uncertainty.state_tubes` and
    :meth:`Uncertainty.input_tubes` (``propagate_tubes_ms`` before the tube kernel).
``propagate_batch_per_s``
    Trajectories with state and input tubes per second: B = 256 parameter points
    sampled in the uncertainty set, one batched :meth:`ClosedLoopSystem.tubes` call over
    all cores (groups of 8 runs in the SIMD lanes of the batched tube kernel, bitwise
    the runs one at a time); B over the median of 5 calls (after a warm-up).
``peak_memory_mb``
    Peak traced memory (``tracemalloc``: numpy's arrays; the kernels' work space is a few
    kB) of one run at N = 300 and N = 10 000 steps, ``{"tubes": {N: MB},
    "propagate_then_tubes": {N: MB}}``.
``casadi_vm_propagate_tubes_ms``, ``casadi_c_propagate_ms``
    Baselines, with ``--baselines`` (else ``null``), in the same run: propagate + tubes
    through CasADi's virtual machine (median of 5), and the straightforward formulation,
    :meth:`ClosedLoopSystem.propagation_function` of all 40 columns as CasADi-generated C
    at ``-O3`` (median of 20 calls; its first build compiles for about half a minute).
``build_s``
    The one-time cost left out above: building the system and its first propagation
    and simulation (compiling the kernels, or loading them from the cache).
``monte_carlo_1500_s``
    Median wall time of 3 campaigns (after a warm-up) of 1500 perturbed nonlinear
    simulations (:func:`sensitube.core.campaign.simulate_batches`, in-process).
``plan_solve_s``
    The robust trajectory optimisation's solve time, cold: from the straight line,
    nothing built before (:func:`sensitube.studies.plan.benchmark_solve` on the
    ``sensitube plan`` defaults), ``null`` when that is not available or with ``--no-plan``.
``plan_warm_solve_s``
    The same robust solve from the nominal plan (its point and multipliers), the solver
    built (replanning); ``null`` as above.
``mpc_solve_median_ms``, ``mpc_solve_p99_ms``
    The robust MPC's replanning time (wall clock: building the horizon's data, at most
    3 IPOPT iterations from the shifted previous solution, the feasibility check) over
    every in-flight replanning of :data:`MPC_FLIGHTS` perturbed Tilthex flights of the
    default ``sensitube mpc`` scenario (1 s horizon, constraints on 0.025 s and
    sensitivities on 0.05 s, a plan every 0.1 s;
    :func:`sensitube.studies.mpc.benchmark_mpc`), after its first plans are solved (and
    its kernels compiled or loaded); ``null`` with ``--no-plan``.
``mpc_quadrotor_solve_median_ms``, ``mpc_quadrotor_solve_p99_ms``
    The same for the quadrotor's default scenario; ``null`` with ``--no-plan`` or
    ``--no-robots``.
``robots``
    For each other robot (:data:`OTHER_ROBOTS`, :func:`sensitube.robots.get_robot`) on its
    first default validation case with its uncertainty preset, ``T = 3 s``,
    ``dt = 0.01 s``: ``propagate_tubes_ms`` and ``propagate_then_tubes_ms`` as above
    (medians of ``--runs``; before, the robots' ``propagate_tubes_ms`` was the two-step
    figure), ``n_uncertain`` (its tracked columns), ``build_s``, ``n_steps``, ``dt_s`` and
    both figures per integration step, ``propagate_tubes_us_per_step`` and
    ``propagate_then_tubes_us_per_step``; ``null`` with ``--no-robots``.
    The UR5's first build compiles a large kernel (minutes, then cached).
    ``quadrotor_indi`` (:data:`SAMPLED_ROBOTS`) is the quadrotor under the sampled-data
    INDI of ``[controller] kind = "indi"`` at its defaults (50 Hz, one Euler step per
    period, so ``dt`` = 0.02 s and 150 steps), on the same case and uncertainty, with
    ``per_step_vs_continuous``: its ``propagate_tubes_us_per_step`` over the continuous
    quadrotor's (issue 22's target: at most 1.5).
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
KEYS = ("propagate_tubes_ms", "build_s", "monte_carlo_1500_s", "plan_solve_s",
        "propagate_then_tubes_ms", "propagate_batch_per_s", "peak_memory_mb",
        "casadi_vm_propagate_tubes_ms", "casadi_c_propagate_ms", "plan_warm_solve_s",
        "propagate_tubes_one_thread_ms", "propagate_tubes_order2_ms", "mpc_solve_median_ms",
        "mpc_solve_p99_ms", "mpc_quadrotor_solve_median_ms", "mpc_quadrotor_solve_p99_ms",
        "robots", "machine")
#: Parameter points of ``propagate_batch_per_s``; horizons of ``peak_memory_mb``.
BATCH, MEMORY_HORIZONS = 256, (300, 10_000)
#: The robots besides the Tilthex whose propagation ``robots`` times.
OTHER_ROBOTS = ("quadrotor", "ur5")
#: Sampled-data loops ``robots`` also times, by key: ``(robot, [controller] kind)``, at
#: the kind's default sample period (their ``dt``).
SAMPLED_ROBOTS = {"quadrotor_indi": ("quadrotor", "indi")}
DURATION, DT, SAMPLES, SEED = 3.0, 0.01, 1500, 2024
#: Timed calls of ``propagate_tubes_order2_ms`` (each about 0.2 s).
ORDER2_RUNS = 20
#: Perturbed flights of the MPC rows (24 replannings each in the default scenarios).
MPC_FLIGHTS = 5


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--runs", type=int, default=100, metavar="N",
                        help="timed propagations for the median (>= 30, default 100)")
    parser.add_argument("--no-plan", action="store_true",
                        help="skip the robust trajectory optimisation and the MPC (tens of "
                             "seconds)")
    parser.add_argument("--baselines", action="store_true",
                        help="also time CasADi's virtual machine and CasADi-generated C -O3 "
                             "(the first build of the latter compiles for ~30 s)")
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
    from .._engine import toolchain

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
        compiler = toolchain.find_compiler()
        version = subprocess.run([*compiler, "--version"], capture_output=True, text=True)
        info.update(compiler=(version.stdout.splitlines() or [" ".join(compiler)])[0],
                    flags=" ".join(toolchain.kernel_flags()), simd_lanes=toolchain.lanes(),
                    simulation_threads=toolchain.threads(None))
    return info


def _plan_solve_s(skip: bool) -> tuple[float | None, float | None, str, str]:
    """``(cold s, warm s, cold note, warm note)`` of the robust solve."""
    if skip:
        return None, None, "skipped (--no-plan)", "skipped (--no-plan)"
    try:
        from ..studies.plan import PlanConfig, benchmark_solve
    except ImportError as error:
        return None, None, f"not available ({error})", f"not available ({error})"

    result = benchmark_solve(PlanConfig())

    def note(converged, iterations, extra):
        state = "converged" if converged else "did not converge"
        return f"{state} in {iterations} iterations, {extra}"

    return (float(result["solve_time_s"]), float(result["warm_solve_time_s"]),
            note(result["converged"], result["iterations"], f"setup {result['setup_s']:.2f} s"),
            note(result["warm_converged"], result["warm_iterations"], "from the nominal plan"))


def _mpc_figures(robot: str | None) -> dict | None:
    """:func:`sensitube.studies.mpc.benchmark_mpc` of the default scenario of ``robot``
    (``None``: the Tilthex), or ``None`` where the study is not available."""
    try:
        from ..studies.mpc import MPCConfig, benchmark_mpc
    except ImportError:
        return None
    from ..robots import get_robot

    config = MPCConfig() if robot is None else MPCConfig.from_mapping(
        {"robot": {"name": robot}}, robot=get_robot(robot))
    return benchmark_mpc(config, flights=MPC_FLIGHTS)


def peak_memory_mb(function) -> float:
    """Peak memory traced by ``tracemalloc`` during ``function()``, in MB."""
    import tracemalloc

    tracemalloc.start()
    try:
        function()
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def _memory(system, uncertainty, q0, p, reference, columns) -> dict:
    figures = {"tubes": {}, "propagate_then_tubes": {}}
    for n_steps in MEMORY_HORIZONS:
        dt = DURATION / n_steps  # the same manoeuvre on a finer grid
        stages = system.reference_stages(reference, dt, n_steps)
        figures["tubes"][n_steps] = peak_memory_mb(
            lambda: system.tubes(q0, p, stages, dt, n_steps, uncertainty))
        figures["propagate_then_tubes"][n_steps] = peak_memory_mb(lambda: (
            lambda nominal: (uncertainty.state_tubes(nominal), uncertainty.input_tubes(nominal))
        )(system.propagate(q0, p, stages, dt, n_steps, **columns)))
    return figures


def _baselines(uncertainty, q0, p, stages, n_steps, columns) -> tuple[float, float]:
    """CasADi's virtual machine (propagate + tubes) and CasADi-generated C -O3 (the
    propagation function of all columns), in ms."""
    from .._engine import kernels
    from ..robots.tilthex import model as tilthex

    slow = tilthex.make_system(compile=False)

    def vm():
        nominal = slow.propagate(q0, p, stages, DT, n_steps, **columns)
        return uncertainty.state_tubes(nominal), uncertainty.input_tubes(nominal)

    vm_ms = 1e3 * median(vm, 5)
    function = kernels.compiled(slow.propagation_function(n_steps))
    x0 = np.concatenate([q0, np.zeros(slow.n_xi)])
    S0 = np.zeros((slow.n_x, slow.n_gamma))
    S0[: slow.n_q, slow.n_p:] = np.eye(slow.n_q)
    c_ms = 1e3 * median(lambda: function(x0, S0, stages.T, p, DT), 20)
    return vm_ms, c_ms


def _robot_figures(name: str, runs: int, kind: str = "continuous") -> dict:
    """The figures of one robot under its controller ``kind`` (see ``robots`` above)."""
    from ..robots import get_robot, with_controller

    began = time.perf_counter()
    robot = with_controller(get_robot(name), kind)
    system = robot.make_system()
    dt = DT if system.sample_period is None else system.sample_period
    case = robot.default_cases[0]
    uncertainty = robot.uncertainty()
    p, q0 = robot.nominal_parameters(), robot.initial_state(case["start"])
    n_steps = int(round(DURATION / dt))
    stages = system.reference_stages(robot.reference(case["start"], case["goal"], DURATION),
                                     dt, n_steps)
    columns = dict(parameters=uncertainty.parameter_bounds > 0,
                   initial_states=uncertainty.initial_state_bounds > 0)

    def propagate_then_tubes():
        nominal = system.propagate(q0, p, stages, dt, n_steps, **columns)
        return uncertainty.state_tubes(nominal), uncertainty.input_tubes(nominal)

    def tubes():
        return system.tubes(q0, p, stages, dt, n_steps, uncertainty)

    propagate_then_tubes()
    tubes()
    build_s = time.perf_counter() - began
    tubes_ms, then_ms = 1e3 * median(tubes, runs), 1e3 * median(propagate_then_tubes, runs)
    return {"propagate_tubes_ms": tubes_ms, "propagate_then_tubes_ms": then_ms,
            "n_uncertain": int(np.count_nonzero(uncertainty.semi_axes)), "build_s": build_s,
            "n_steps": n_steps, "dt_s": dt,
            "propagate_tubes_us_per_step": 1e3 * tubes_ms / n_steps,
            "propagate_then_tubes_us_per_step": 1e3 * then_ms / n_steps}


def _robots(runs: int) -> dict:
    """The ``robots`` entry: :data:`OTHER_ROBOTS`, then :data:`SAMPLED_ROBOTS` with their
    per-step time over their continuous robot's."""
    figures = {name: _robot_figures(name, runs) for name in OTHER_ROBOTS}
    for key, (name, kind) in SAMPLED_ROBOTS.items():
        sampled = _robot_figures(name, runs, kind)
        continuous = figures.get(name) or _robot_figures(name, runs)
        sampled["per_step_vs_continuous"] = (sampled["propagate_tubes_us_per_step"]
                                             / continuous["propagate_tubes_us_per_step"])
        figures[key] = sampled
    return figures


def measure(runs: int = 100, plan: bool = True, baselines: bool = False,
            robots: bool = True) -> tuple[dict, dict]:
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

    def propagate_then_tubes():
        nominal = system.propagate(q0, p, stages, DT, n_steps, **columns)
        return uncertainty.state_tubes(nominal), uncertainty.input_tubes(nominal)

    propagate_tubes_ms = 1e3 * median(
        lambda: system.tubes(q0, p, stages, DT, n_steps, uncertainty), runs)
    one_thread_ms = 1e3 * median(
        lambda: system.tubes(q0, p, stages, DT, n_steps, uncertainty, threads=1), runs)
    propagate_then_tubes_ms = 1e3 * median(propagate_then_tubes, runs)
    order2_ms = 1e3 * median(
        lambda: system.tubes(q0, p, stages, DT, n_steps, uncertainty, order=2), ORDER2_RUNS)
    points = p + uncertainty.sample(np.random.default_rng(SEED), BATCH)[0]
    batch_s = median(lambda: system.tubes(q0, points, stages, DT, n_steps, uncertainty), 5)
    memory = _memory(system, uncertainty, q0, p, reference, columns)
    vm_ms = c_ms = None
    if baselines:
        vm_ms, c_ms = _baselines(uncertainty, q0, p, stages, n_steps, columns)
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(SEED), SAMPLES)
    perturbations = Perturbations.around(q0, p, d_q0, d_p)
    monte_carlo_s = median(lambda: simulate_batches(system, perturbations, stages, DT, n_steps),
                            3)
    plan_solve_s, plan_warm_solve_s, plan_note, warm_note = _plan_solve_s(not plan)
    others = _robots(runs) if robots else None
    mpc = _mpc_figures(None) if plan else None
    mpc_quadrotor = _mpc_figures("quadrotor") if plan and robots else None

    def solve(measured, stat):
        return None if measured is None else measured["robust"]["solve_ms"][stat]

    figures = dict(propagate_tubes_ms=propagate_tubes_ms,
                   propagate_tubes_one_thread_ms=one_thread_ms, build_s=build_s,
                   propagate_tubes_order2_ms=order2_ms,
                   monte_carlo_1500_s=monte_carlo_s, plan_solve_s=plan_solve_s,
                   propagate_then_tubes_ms=propagate_then_tubes_ms,
                   propagate_batch_per_s=BATCH / batch_s, peak_memory_mb=memory,
                   casadi_vm_propagate_tubes_ms=vm_ms, casadi_c_propagate_ms=c_ms,
                   plan_warm_solve_s=plan_warm_solve_s, robots=others,
                   mpc_solve_median_ms=solve(mpc, "median"), mpc_solve_p99_ms=solve(mpc, "p99"),
                   mpc_quadrotor_solve_median_ms=solve(mpc_quadrotor, "median"),
                   mpc_quadrotor_solve_p99_ms=solve(mpc_quadrotor, "p99"),
                   machine=machine(system))
    notes = {"propagate_tubes_ms": f"median of {runs} runs, 25 tracked columns, tubes in the "
                                   "kernel, two halves on two threads",
             "propagate_tubes_one_thread_ms": f"median of {runs} runs, threads=1",
             "propagate_tubes_order2_ms": f"median of {ORDER2_RUNS} runs, second-order tubes",
             "propagate_then_tubes_ms": f"median of {runs} runs: propagate, then numpy tubes",
             "propagate_batch_per_s": f"B = {BATCH} parameter points, median of 5 calls",
             "casadi_vm_propagate_tubes_ms": "median of 5" if baselines else "--baselines",
             "casadi_c_propagate_ms": "all 40 columns, median of 20" if baselines else "--baselines",
             "monte_carlo_1500_s": "median of 3 campaigns", "plan_solve_s": plan_note,
             "plan_warm_solve_s": warm_note}
    for key, measured in (("mpc", mpc), ("mpc_quadrotor", mpc_quadrotor)):
        if measured is None:
            note = "skipped (--no-plan or --no-robots)"
            notes[f"{key}_solve_median_ms"] = notes[f"{key}_solve_p99_ms"] = note
            continue
        robust = measured["robust"]
        cpu = robust["solve_cpu_ms"]
        notes[f"{key}_solve_median_ms"] = (
            f"{robust['replannings']} replannings of {measured['flights']} flights, thread CPU "
            f"median {cpu['median']:.3g} ms, {robust['failed_solves']} failed")
        notes[f"{key}_solve_p99_ms"] = (f"max {robust['solve_ms']['max']:.3g} ms wall, "
                                        f"{cpu['p99']:.3g} ms CPU p99, load "
                                        f"{measured.get('load_average_1min', 'n/a')}")
    return {key: figures[key] for key in KEYS}, notes


def run(args: argparse.Namespace) -> int:
    if args.runs < 30:
        raise ValueError(f"--runs must be >= 30 (a median of at least 30 runs), got {args.runs}")
    figures, notes = measure(args.runs, plan=not args.no_plan, baselines=args.baselines,
                             robots=not args.no_robots)
    if args.json:
        json.dump(figures, sys.stdout, indent=2)
        print()
        return 0
    for key in KEYS[:-2]:
        value = figures[key]
        text = ("null" if value is None else json.dumps(value) if isinstance(value, dict)
                else f"{value:.4g}")
        note = notes.get(key, "")
        print(f"{key:30s} {text:>10s}   {note}")
    for name, values in (figures["robots"] or {}).items():
        ratio = values.get("per_step_vs_continuous")
        print(f"{name + ' propagate_tubes_ms':30s} {values['propagate_tubes_ms']:>10.4g}   "
              f"{values['n_uncertain']} tracked columns, {values['n_steps']} steps of "
              f"{values['dt_s']:g} s, {values['propagate_tubes_us_per_step']:.3g} us/step"
              + ("" if ratio is None else f" ({ratio:.2f} x continuous)")
              + f", build {values['build_s']:.3g} s")
    for key, value in figures["machine"].items():
        print(f"  {key}: {value}")
    return 0
