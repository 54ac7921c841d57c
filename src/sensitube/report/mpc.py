"""The figures and the HTML report of ``sensitube mpc``, drawn from an in-memory
:class:`~sensitube.studies.mpc.MPCResult`.

* ``tubes.png``: the first perturbed robot's robust and nominal MPC seen from above at
  four replanning instants: the obstacle where it is then (and inflated by the body
  radius), where the planner predicts it over the horizon, the predicted nominal path
  from the measured state with the robust MPC's position tube (the per-axis radii of
  eq. 17 as boxes), and the path flown before and after;
* ``clearance.png``: every run's clearance to the obstacles against time, both MPCs;
* ``solve_times.png``: the histogram of the solve times of every in-flight replanning
  (wall and thread CPU time) against 20 and 50 ms;
* ``paths.png``: every flown path from above;
* ``report.html``: the counts, the figures and an interactive 3-D replay (plotly,
  inlined: it works without a network) of the first robot: the moving obstacle, the
  robot's body points, its flown path and, at each replanning, the predicted path and
  position tube of the robust MPC.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_mpc_report", "plot_tubes", "plot_clearance", "plot_solve_times",
           "plot_paths", "replay_figure", "instants"]

_COLOURS = {"robust": "#1f77b4", "nominal": "#d62728"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def instants(flight, obstacles, count: int = 4) -> list:
    """``count`` replanning records of a kept flight: from the first one that knows the
    last-appearing obstacle to the one before the closest approach."""
    records = flight.records[1:]
    if not records:
        return []
    appears = max((o.appears_at for o in obstacles), default=0.0)
    closest = float(flight.t[np.argmin(flight.clearance.min(axis=1))])
    first = min(range(len(records)), key=lambda i: abs(records[i].time - appears)
                if records[i].time >= appears - 1e-9 else np.inf)
    last = max(first, max((i for i, r in enumerate(records) if r.time <= closest),
                          default=first))
    picks = np.unique(np.linspace(first, last, count).round().astype(int))
    return [records[i] for i in picks]


def _prediction(setup, name, flight, record):
    """Predicted positions ``(N+1, 3)``, per-axis position tubes (robust) and times."""
    mpc = setup.mpcs[name]
    reference = mpc.reference_at(_state_of(flight), record)
    prediction = mpc.predict(record.time, record.measured_state, reference)
    rows = setup.robot.position_rows
    position = prediction["x"][:, rows]
    tube = None
    if name == "robust":
        tube = prediction["radius"](prediction["S"][:, rows, :])
    return prediction["t"], position, tube


def _predicted_clearance(setup, name, flight, record):
    """Times, the predicted clearance (the closest body point to the nearest known
    obstacle, minus r_obs + r_body) over the horizon and, for the robust MPC, its tube
    (eqs. 17, 27 on the distance's sensitivity, from the measured state)."""
    mpc = setup.mpcs[name]
    reference = mpc.reference_at(_state_of(flight), record)
    prediction = mpc.predict(record.time, record.measured_state, reference)
    problem = mpc.problem
    system = problem.system
    known = [i for i, o in enumerate(setup.obstacles) if o.known_at(record.time)]
    if not known:
        return prediction["t"], None, None
    terms = mpc._distance_terms()
    centres = np.hstack([o.centre_at(prediction["t"]) for o in setup.obstacles])
    n_q, m = system.n_q, problem.columns.size
    kept_p = problem.columns[problem.columns < system.n_p]
    best, tube = [], []
    for k, t in enumerate(prediction["t"]):
        d, dq, dp = (np.array(v) for v in terms(prediction["x"][k, :n_q], problem.p_nominal,
                                                 centres[k]))
        d = d.reshape(-1)
        safe = np.repeat([o.radius + setup.config.body_radius for o in setup.obstacles],
                         setup.n_points)
        rows = np.concatenate([np.arange(i * setup.n_points, (i + 1) * setup.n_points)
                               for i in known])
        j = rows[np.argmin((d - safe)[rows])]
        best.append(d[j] - safe[j])
        G = dq[j] @ prediction["S"][k, :n_q, :]
        G[:kept_p.size] += dp[j, kept_p]
        tube.append(G)
    tube = prediction["radius"](np.array(tube)[:, None, :])[:, 0] if name == "robust" else None
    return prediction["t"], np.array(best), tube


class _State:
    def __init__(self, reference):
        self.reference = reference


def _state_of(flight):
    return _State(flight.reference)


_VIEWS = ((0, 1, "top view"), (0, 2, "side view"))
_AXES = "xyz"


def plot_tubes(result, path: Path) -> None:
    """``tubes.png`` (module docstring): a top view (x, y) and a side view (x, z) at each
    of four replanning instants."""
    plt = _pyplot()
    import matplotlib.patches as patches

    setup, config = result.setup, result.config
    robust, nominal = result.flights["robust"][0], result.flights["nominal"][0]
    picks = instants(robust, setup.obstacles)
    columns = max(len(picks), 1)
    fig, axes = plt.subplots(3, columns, figsize=(4.3 * columns, 10.6), squeeze=False)
    start, goal = np.asarray(config.start), np.asarray(config.goal)
    predictions = {}
    for column, record in enumerate(picks):
        for name, flight in (("robust", robust), ("nominal", nominal)):
            same = [r for r in flight.records[1:] if abs(r.time - record.time) < 1e-9]
            predictions[name, column] = _prediction(setup, name, flight, same[0]) if same else None
    for row, (a, b, view) in enumerate(_VIEWS):
        for column, record in enumerate(picks):
            ax, t = axes[row][column], record.time
            for i, obstacle in enumerate(setup.obstacles):
                if not obstacle.known_at(t):
                    continue
                centre = obstacle.centre_at([t])[0]
                future = obstacle.centre_at(t + np.linspace(0, config.horizon, 6))
                ax.plot(future[:, a], future[:, b], ":", color="0.5", lw=1,
                        label="obstacle over the horizon" if i == 0 else None)
                ax.add_patch(patches.Circle((centre[a], centre[b]), obstacle.radius,
                                            color="0.6", alpha=0.6,
                                            label="obstacle now" if i == 0 else None))
                ax.add_patch(patches.Circle((centre[a], centre[b]),
                                            obstacle.radius + config.body_radius, fill=False,
                                            ls="--", color="0.4",
                                            label="+ body radius" if i == 0 else None))
                other = 3 - a - b  # the axis the view looks along
                ax.annotate(f"{_AXES[other]} = {centre[other]:.2f} m", (centre[a], centre[b]),
                            ha="center", va="center", fontsize=7, color="0.2")
            for name, flight in (("robust", robust), ("nominal", nominal)):
                colour = _COLOURS[name]
                done = flight.t <= t + 1e-9
                ax.plot(flight.position[done, a], flight.position[done, b], color=colour, lw=1.2)
                ax.plot(flight.position[~done, a], flight.position[~done, b], color=colour,
                        lw=0.8, ls=":", alpha=0.8)
                prediction = predictions.get((name, column))
                if prediction is None:
                    continue
                _, position, tube = prediction
                ax.plot(position[:, a], position[:, b], color=colour, lw=2.4,
                        label=f"{name} MPC: predicted over the horizon")
                if tube is not None:
                    for k in range(len(position)):
                        ax.add_patch(patches.Rectangle(
                            (position[k, a] - tube[k, a], position[k, b] - tube[k, b]),
                            2 * tube[k, a], 2 * tube[k, b], color=colour, alpha=0.35, lw=0))
                    ax.plot([], [], color=colour, alpha=0.5, lw=6,
                            label="robust MPC: position tube (per axis)")
            ax.plot(start[a], start[b], "k^", ms=6)
            ax.plot(goal[a], goal[b], "k*", ms=9)
            ax.set_title(f"{view}, replanning at t = {t:.2f} s", fontsize=9)
            ax.set_aspect("equal")
            ax.set_xlabel(f"{_AXES[a]} [m]")
            ax.set_ylabel(f"{_AXES[b]} [m]")
            ax.grid(alpha=0.3)
    for column, record in enumerate(picks):
        ax = axes[2][column]
        for name, flight in (("robust", robust), ("nominal", nominal)):
            colour = _COLOURS[name]
            same = [r for r in flight.records[1:] if abs(r.time - record.time) < 1e-9]
            if not same:
                continue
            times, clearance, tube = _predicted_clearance(setup, name, flight, same[0])
            if clearance is None:
                continue
            ax.plot(times, clearance, color=colour, lw=2, label=f"{name} MPC: predicted")
            if tube is not None:
                ax.fill_between(times, clearance - tube, clearance + tube, color=colour,
                                alpha=0.3, lw=0, label="robust MPC: distance tube")
            window = (flight.t >= times[0] - 1e-9) & (flight.t <= times[-1] + 1e-9)
            ax.plot(flight.t[window], flight.clearance[window].min(axis=1), color=colour,
                    lw=0.9, ls="--", label=f"{name} MPC: flown")
        ax.axhline(0.0, color="k", lw=1)
        ax.set_title(f"clearance over the horizon from t = {record.time:.2f} s", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("clearance [m]")
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    more, more_labels = axes[2][-1].get_legend_handles_labels()
    fig.legend(handles + more, labels + more_labels, loc="lower center", ncol=5, fontsize=8,
               frameon=False)
    fig.suptitle("The first perturbed robot: each MPC's prediction from its measured state "
                 "(thin: flown before, dotted: flown after)", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_clearance(result, path: Path) -> None:
    """``clearance.png``: the clearance of every run (the smallest over the obstacles)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for name in ("nominal", "robust"):
        entry = result.entries[name]
        for i, flight in enumerate(result.flights[name]):
            clearance = flight.clearance.min(axis=1)
            shown = np.isfinite(clearance)
            ax.plot(flight.t[shown], clearance[shown], color=_COLOURS[name], lw=0.6, alpha=0.35,
                    label=(f"{name} MPC: {entry['collisions']} of {entry['runs']} runs collide"
                           if i == 0 else None))
    ax.axhline(0.0, color="k", lw=1)
    ax.set_ylim(-0.15, 0.6)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("clearance [m]: distance - r_obs - r_body")
    ax.set_title("Body points to the obstacles, every perturbed run on the truth model")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_solve_times(result, path: Path) -> None:
    """``solve_times.png``: the solve-time histogram of both MPCs."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    values = {name: 1e3 * np.concatenate([f.solve_s for f in result.flights[name]])
              for name in ("robust", "nominal")}
    cpu = {name: 1e3 * np.concatenate([f.solve_cpu_s for f in result.flights[name]])
           for name in ("robust", "nominal")}
    top = max(60.0, max((v.max() for v in values.values() if v.size), default=60.0))
    bins = np.linspace(0.0, top * 1.02, 80)
    for name in ("robust", "nominal"):
        if not values[name].size:
            continue
        ax.hist(values[name], bins=bins, color=_COLOURS[name], alpha=0.5,
                label=f"{name} MPC, wall: median {np.median(values[name]):.1f} ms, "
                      f"p99 {np.percentile(values[name], 99):.1f} ms")
        ax.hist(cpu[name], bins=bins, histtype="step", color=_COLOURS[name], lw=1.2,
                label=f"{name} MPC, thread CPU: median {np.median(cpu[name]):.1f} ms")
    for line, text in ((20.0, "20 ms"), (50.0, "50 ms")):
        ax.axvline(line, color="k", ls="--", lw=1)
        ax.text(line, ax.get_ylim()[1] * 0.95, f" {text}", va="top", fontsize=8)
    ax.set_xlabel("replanning time [ms] (data, IPOPT, check)")
    ax.set_ylabel("replannings")
    ax.set_yscale("log")
    ax.set_title(f"{sum(v.size for v in values.values())} in-flight replannings "
                 f"(at most {result.config.solver.max_iter} IPOPT iterations each)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_paths(result, path: Path) -> None:
    """``paths.png``: every flown path from above and from the side; the obstacles at the
    first robot's closest approach."""
    plt = _pyplot()
    import matplotlib.patches as patches

    fig, axes = plt.subplots(2, 2, figsize=(12, 8.2), squeeze=False)
    setup, config = result.setup, result.config
    first = result.flights["robust"][0]
    k = int(np.argmin(first.clearance.min(axis=1)))
    for column, name in enumerate(("robust", "nominal")):
        flights, entry = result.flights[name], result.entries[name]
        for row, (a, b, view) in enumerate(_VIEWS):
            ax = axes[row][column]
            for flight in flights:
                colour = "k" if flight.collided else _COLOURS[name]
                ax.plot(flight.position[:, a], flight.position[:, b], color=colour, lw=0.5,
                        alpha=0.8 if flight.collided else 0.3)
            for obstacle in setup.obstacles:
                centre = obstacle.centre_at([first.t[k]])[0]
                ax.add_patch(patches.Circle((centre[a], centre[b]), obstacle.radius,
                                            color="0.6", alpha=0.6))
                ax.add_patch(patches.Circle((centre[a], centre[b]),
                                            obstacle.radius + config.body_radius, fill=False,
                                            ls="--", color="0.4"))
                track = obstacle.centre_at(np.linspace(obstacle.appears_at, first.t[-1], 20))
                ax.plot(track[:, a], track[:, b], ":", color="0.5")
            ax.set_title(f"{name} MPC, {view}: {entry['collisions']} of {entry['runs']} runs "
                         "collide (black)", fontsize=10)
            ax.set_aspect("equal")
            ax.set_xlabel(f"{_AXES[a]} [m]")
            ax.set_ylabel(f"{_AXES[b]} [m]")
            ax.grid(alpha=0.3)
    fig.suptitle(f"Flown paths; obstacles (and the dotted track of their centres) at the first "
                 f"robot's closest approach, t = {first.t[k]:.2f} s", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- the replay
def _sphere_lines(centre, radius, rings: int = 8, points: int = 24):
    """A wireframe sphere as one line trace (None-separated)."""
    xs, ys, zs = [], [], []
    angle = np.linspace(0, 2 * np.pi, points)
    for polar in np.linspace(0.15 * np.pi, 0.85 * np.pi, rings):
        xs += list(centre[0] + radius * np.sin(polar) * np.cos(angle)) + [None]
        ys += list(centre[1] + radius * np.sin(polar) * np.sin(angle)) + [None]
        zs += list(np.full(points, centre[2] + radius * np.cos(polar))) + [None]
    for azimuth in np.linspace(0, np.pi, rings // 2, endpoint=False):
        polar = np.linspace(0, 2 * np.pi, points)
        xs += list(centre[0] + radius * np.sin(polar) * np.cos(azimuth)) + [None]
        ys += list(centre[1] + radius * np.sin(polar) * np.sin(azimuth)) + [None]
        zs += list(centre[2] + radius * np.cos(polar)) + [None]
    return xs, ys, zs


def _boxes(position, tube, every: int = 2):
    """The per-axis tube as the edges of a box at every ``every``-th node."""
    xs, ys, zs = [], [], []
    for k in range(0, len(position), every):
        c, a = position[k], tube[k]
        for sign in (-1, 1):
            ring = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float)
            xs += list(c[0] + a[0] * ring[:, 0]) + [None]
            ys += list(c[1] + a[1] * ring[:, 1]) + [None]
            zs += list(np.full(5, c[2] + sign * a[2])) + [None]
    return xs, ys, zs


def replay_figure(result) -> dict:
    """The plotly figure (a dict) of the 3-D replay of the first robot (module
    docstring): one frame per replanning."""
    setup, config = result.setup, result.config
    robust, nominal = result.flights["robust"][0], result.flights["nominal"][0]
    records = robust.records[1:]
    data = [
        {"type": "scatter3d", "mode": "lines", "name": "robust MPC: flown path",
         "x": robust.position[:, 0], "y": robust.position[:, 1], "z": robust.position[:, 2],
         "line": {"color": _COLOURS["robust"], "width": 3}, "opacity": 0.35},
        {"type": "scatter3d", "mode": "lines", "name": "nominal MPC: flown path",
         "x": nominal.position[:, 0], "y": nominal.position[:, 1],
         "z": nominal.position[:, 2],
         "line": {"color": _COLOURS["nominal"], "width": 3}, "opacity": 0.35},
        {"type": "scatter3d", "mode": "markers", "name": "start, goal",
         "x": [config.start[0], config.goal[0]], "y": [config.start[1], config.goal[1]],
         "z": [config.start[2], config.goal[2]],
         "marker": {"size": 5, "color": "black", "symbol": ["diamond", "x"]}},
    ]
    animated = len(data)

    def frame_traces(t, record):
        traces = []
        for obstacle in setup.obstacles:
            if obstacle.known_at(t):
                x, y, z = _sphere_lines(obstacle.centre_at([t])[0], obstacle.radius)
            else:
                x = y = z = []
            traces.append({"type": "scatter3d", "mode": "lines", "x": x, "y": y, "z": z,
                           "line": {"color": "#555", "width": 2}, "name": "obstacle"})
        for name, flight in (("robust", robust), ("nominal", nominal)):
            k = int(round(t / config.verification_dt))
            k = min(k, len(flight.t) - 1)
            points = setup.body_points(flight.states[k:k + 1])[0]
            traces.append({"type": "scatter3d", "mode": "markers", "x": points[0],
                           "y": points[1], "z": points[2],
                           "marker": {"size": 3, "color": _COLOURS[name]},
                           "name": f"{name} MPC: body points"})
        _, position, tube = _prediction(setup, "robust", robust, record)
        traces.append({"type": "scatter3d", "mode": "lines", "x": position[:, 0],
                       "y": position[:, 1], "z": position[:, 2],
                       "line": {"color": _COLOURS["robust"], "width": 6},
                       "name": "robust MPC: predicted path"})
        x, y, z = _boxes(position, tube)
        traces.append({"type": "scatter3d", "mode": "lines", "x": x, "y": y, "z": z,
                       "line": {"color": _COLOURS["robust"], "width": 1},
                       "opacity": 0.5, "name": "robust MPC: position tube"})
        return traces

    # a frame every replanning period over the whole flight, with the latest prediction
    times = np.arange(0.0, robust.t[-1] + 1e-9, config.replan_period)[1:]
    times = times[::max(1, len(times) // 60)]
    latest = [max((r for r in records if r.time <= t + 1e-9), key=lambda r: r.time,
                  default=robust.records[0]) for t in times]
    frames = [frame_traces(t, r) for t, r in zip(times, latest)]
    chosen = [type("Frame", (), {"time": t}) for t in times]
    indices = list(range(animated, animated + len(frames[0]))) if frames else []
    data += frames[0] if frames else []
    # the slider restyles the animated traces (no plotly frames: the page's plain
    # Plotly.newPlot draws it)
    steps = [{"method": "restyle", "label": f"{r.time:.2f}",
              "args": [{key: [trace[key] for trace in traces] for key in ("x", "y", "z")},
                       indices]} for r, traces in zip(chosen, frames)]
    positions = np.vstack([robust.position, nominal.position])
    low, high = positions.min(axis=0) - 0.6, positions.max(axis=0) + 0.6
    for obstacle in setup.obstacles:
        track = obstacle.centre_at(np.array([obstacle.appears_at, robust.t[-1]]))
        low = np.minimum(low, track.min(axis=0) - obstacle.radius)
        high = np.maximum(high, track.max(axis=0) + obstacle.radius)
    layout = {
        "scene": {"xaxis": {"title": {"text": "x [m]"}, "range": [low[0], high[0]]},
                  "yaxis": {"title": {"text": "y [m]"}, "range": [low[1], high[1]]},
                  "zaxis": {"title": {"text": "z [m]"}, "range": [low[2], high[2]]},
                  "aspectmode": "manual",
                  "aspectratio": dict(zip("xyz", ((high - low) / (high - low).max()).tolist()))},
        "margin": {"l": 0, "r": 0, "t": 40, "b": 0},
        "legend": {"x": 0.01, "y": 0.99},
        "title": {"text": "Replay of the first perturbed robot: obstacle, body points, and the "
                          "robust MPC's predicted path and position tube at each replanning"},
        "sliders": [{"steps": steps, "x": 0.15, "len": 0.8, "y": 0.02,
                     "currentvalue": {"prefix": "t = ", "suffix": " s (the prediction of the "
                                      "latest replanning)"}}],
    }
    return {"data": data, "layout": layout}


# --------------------------------------------------------------------------- the page
def _row(label, entries, key, fmt="{}"):
    return [label] + [fmt.format(entries[name][key]) if entries[name][key] is not None else "-"
                      for name in ("robust", "nominal")]


def write_mpc_report(result, folder: Path) -> None:
    """Every figure of the module docstring and ``report.html`` into ``folder``."""
    from .html import Section, write_report

    folder = Path(folder)
    images = {}
    for name, draw in (("tubes", plot_tubes), ("clearance", plot_clearance),
                       ("solve_times", plot_solve_times), ("paths", plot_paths)):
        images[name] = folder / f"{name}.png"
        draw(result, images[name])
    config, entries = result.config, result.entries
    rows = [["", "robust MPC", "nominal MPC (α = 0)"],
            _row("runs", entries, "runs"),
            _row("collisions (runs)", entries, "collisions"),
            _row("input-limit violations (runs)", entries, "input_limit_violations"),
            _row("min clearance [m]", entries, "min_clearance_m", "{:.4f}"),
            _row("reached the goal (runs)", entries, "reached_goal"),
            _row("failed solves", entries, "failed_solves"),
            _row("replannings", entries, "replannings")]
    for key, label in (("solve_ms", "wall"), ("solve_cpu_ms", "thread CPU")):
        for stat in ("median", "p99", "max"):
            rows.append([f"solve {label} {stat} [ms]"]
                        + [f"{entries[name][key][stat]:.2f}" if entries[name][key][stat]
                           is not None else "-" for name in ("robust", "nominal")])
    obstacles = "; ".join(f"r = {o.radius:g} m at {list(o.centre)} m, velocity "
                          f"{list(o.velocity)} m/s, appearing at {o.appears_at:g} s"
                          for o in config.obstacle)
    text = [
        f"Robot: {result.setup.robot.name}; {config.samples} perturbed robots (mass and "
        "initial position from the uncertainty set) each fly the whole loop twice on the "
        "truth model, once with each MPC.",
        f"Horizon {config.horizon:g} s on a {config.dt:g} s grid, a new plan every "
        f"{config.replan_period:g} s (flown from the next period), at most "
        f"{config.solver.max_iter} IPOPT iterations each, the state estimate within "
        f"±{config.state_estimate:g} m; obstacles: {obstacles}.",
        "A collision is a run whose body points come closer to an existing obstacle than "
        "its radius plus the body radius, at any step of the flown grid.",
    ]
    sections = [
        Section("Robust and nominal MPC", text, rows),
        Section("Tubes at four replanning instants", [
            "The first perturbed robot; the robust MPC's position tube (per-axis radii of "
            "eq. 17, from the measured state, the state estimate as its initial set)."],
            images=[images["tubes"]]),
        Section("3-D replay", ["Drag the slider: the robots and the obstacle every "
                                "replanning period, with the robust MPC's latest prediction."],
                plot=replay_figure(result)),
        Section("Clearances", [], images=[images["clearance"]]),
        Section("Flown paths", [], images=[images["paths"]]),
        Section("Solve times", [
            "Every in-flight replanning: building the horizon's data, IPOPT from the "
            "shifted previous solution, and the feasibility check. Wall time on a shared "
            "machine; thread CPU time is what the budget is checked against."],
            images=[images["solve_times"]]),
    ]
    write_report(folder / "report.html", f"sensitube mpc: {result.setup.robot.name}",
                 sections, meta=f"seed {config.seed}, tube order {config.tube_order}")
