"""The figure of the robot plan study (:mod:`sensitube.studies.robot_plan`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_robot_plan"]

_COLOURS = {"nominal": "tab:red", "robust": "tab:blue"}


def _plane(points: np.ndarray, side: bool) -> np.ndarray:
    """``(..., 2)``: (x, y), or (distance from the z axis, z) for a ``side`` view."""
    if not side:
        return points[..., :2]
    return np.stack([np.hypot(points[..., 0], points[..., 1]), points[..., 2]], axis=-1)


def plot_robot_plan(robot_name: str, nominal, robust, path: Path, *, shown: int = 40,
                    side: bool = False) -> None:
    """Left: the path of the robot's position of both plans around the obstacle's
    cross-section, from above (x, y), or from the side (``side``: distance from the
    root's z axis and height, as an arm's tool lifts over it). Right: the clearance of
    the closest body point in time, nominal, with its tube (eq. 17), and ``shown``
    perturbed runs of each plan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, gap) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.3]})
    for name, result in (("nominal", nominal), ("robust", robust)):
        colour, t = _COLOURS[name], result.plan.trajectory.t
        plane = _plane(result.path, side)
        top.plot(plane[:, 0], plane[:, 1], color=colour, label=f"{name} plan")
        clearance = result.distances - result.safe_distance
        closest = np.argmin(clearance, axis=1)
        rows = np.arange(t.size)
        centre, tube = clearance[rows, closest], result.tubes[rows, closest]
        for b in range(min(shown, result.runs_closest.shape[0])):
            gap.plot(t, 1e3 * result.runs_closest[b], color=colour, alpha=0.25, lw=0.7,
                     label=f"{name}: perturbed runs" if b == 0 else None)
        gap.plot(t, 1e3 * centre, color=colour, lw=2, label=f"{name}: nominal clearance")
        gap.fill_between(t, 1e3 * (centre - tube), 1e3 * (centre + tube), color=colour,
                         alpha=0.2, label=f"{name}: tube (eq. 17)")
    obstacle = nominal.obstacle
    top.add_patch(plt.Circle(_plane(obstacle[:3], side), obstacle[3], color="0.4", alpha=0.5,
                             label="obstacle (section)"))
    top.set(aspect="equal", xlabel="distance from the base axis (m)" if side else "x (m)",
            ylabel="z (m)" if side else "y (m)",
            title=f"{robot_name}: position path, {'side' if side else 'top'} view")
    top.legend(fontsize=8)
    gap.axhline(0.0, color="k", lw=1)
    # zoom on the closest approach: a few tube widths around it
    width = max(float(np.max(r.tubes[np.argmin(np.min(r.distances, axis=1))]))
                for r in (nominal, robust))
    low = min(min(r.runs_closest.min() for r in (nominal, robust)), -width)
    high = 4.0 * max(width, robust.summary()["clearance_m"])
    near = np.flatnonzero(np.min(nominal.distances - nominal.safe_distance, axis=1) < high)
    t = nominal.plan.trajectory.t
    span = max(t[near[-1]] - t[near[0]], 0.1 * t[-1]) if near.size else t[-1]
    gap.set(xlabel="t (s)", ylabel="clearance of the closest body point (mm)",
            ylim=(1.3e3 * low, 1e3 * high),
            xlim=(t[near[0]] - 0.3 * span, t[near[-1]] + 0.3 * span) if near.size else None,
            title=f"closest pass: nominal, tube and "
                  f"{min(shown, robust.runs_closest.shape[0])} perturbed runs per plan")
    gap.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
