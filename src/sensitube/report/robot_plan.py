"""The figure of the robot plan study (:mod:`sensitube.studies.robot_plan`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_robot_plan"]

_COLOURS = {"nominal": "tab:red", "robust": "tab:blue"}


def _closest_plane(result) -> np.ndarray:
    """Unit vectors ``(2, 3)`` of the plane through the obstacle's centre that holds the
    position's tangent at its closest approach and the offset to it: the sphere cuts it
    in a great circle, and the path lies in it where it passes the sphere."""
    offsets = result.path - result.obstacle[:3]
    k = int(np.argmin(np.linalg.norm(offsets, axis=1)))
    tangent = result.path[min(k + 1, len(result.path) - 1)] - result.path[max(k - 1, 0)]
    e1 = tangent / np.linalg.norm(tangent)
    e2 = offsets[k] - (offsets[k] @ e1) * e1
    return np.stack([e1, e2 / np.linalg.norm(e2)])


def plot_robot_plan(robot_name: str, nominal, robust, path: Path, *, shown: int = 40) -> None:
    """Left: the path of the robot's position of both plans around the obstacle's great
    circle, in the plane of :func:`_closest_plane` (the robust plan's). Right: the
    clearance of the closest body point in time, nominal, with its tube (eq. 17), and
    ``shown`` perturbed runs of each plan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plane = _closest_plane(robust)
    fig, (top, gap) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.3]})
    for name, result in (("nominal", nominal), ("robust", robust)):
        colour, t = _COLOURS[name], result.plan.trajectory.t
        view = (result.path - result.obstacle[:3]) @ plane.T
        failed = "" if result.plan.converged else f" (FAILED: {result.plan.status})"
        top.plot(view[:, 0], view[:, 1], color=colour, label=f"{name} plan{failed}: position")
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
    top.add_patch(plt.Circle((0.0, 0.0), obstacle[3], color="0.4", alpha=0.5,
                             label="obstacle (great circle)"))
    reach = 4.0 * obstacle[3]
    top.set(aspect="equal", xlim=(-reach, reach), ylim=(-0.6 * reach, 1.2 * reach),
            xlabel="along the path at the closest approach (m)",
            ylabel="towards the closest approach (m)",
            title=f"{robot_name}: position near the obstacle")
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
