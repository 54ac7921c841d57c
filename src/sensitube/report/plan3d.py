"""An interactive 3D view (plotly figure dict) of a robust plan, its tube and the obstacle."""

from __future__ import annotations

import numpy as np

__all__ = ["plan_figure"]

_RINGS = 40
_RING_POINTS = 24


def _sphere(centre, radius, resolution=24):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, resolution), np.linspace(0, np.pi, resolution))
    return (centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
            centre[2] + radius * np.cos(v))


def _tube_rings(path: np.ndarray, radii: np.ndarray):
    """Circles of radius ``radii[k]`` in the plane normal to the path at ``_RINGS`` times.

    With ``radii = ‖(α_x, α_y, α_z)‖`` each circle bounds the tube's box
    ``|Δp_i| <= α_i`` projected on that plane: a readable, conservative picture of it."""
    xs, ys, zs = [], [], []
    indices = np.linspace(0, len(path) - 1, _RINGS).astype(int)
    for k in indices:
        tangent = path[min(k + 1, len(path) - 1)] - path[max(k - 1, 0)]
        if np.linalg.norm(tangent) < 1e-9:
            tangent = np.array([1.0, 0.0, 0.0])
        tangent /= np.linalg.norm(tangent)
        helper = np.array([0.0, 0.0, 1.0]) if abs(tangent[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        a = np.cross(tangent, helper)
        a /= np.linalg.norm(a)
        b = np.cross(tangent, a)
        angle = np.linspace(0, 2 * np.pi, _RING_POINTS)
        ring = path[k] + radii[k] * (np.outer(np.cos(angle), a) + np.outer(np.sin(angle), b))
        xs += list(ring[:, 0]) + [None]
        ys += list(ring[:, 1]) + [None]
        zs += list(ring[:, 2]) + [None]
    return xs, ys, zs


def plan_figure(plans: dict, obstacle_centre, obstacle_radius: float, propeller_radius: float) -> dict:
    """A plotly figure of the plans.

    ``plans`` maps a label to ``{"position": (N+1, 3), "tube": (N+1, 3) per-axis
    position radii, "propellers": (N+1, 3, 6)}``. The obstacle is drawn with its radius
    and, as a wireframe, inflated by the propeller radius (the set eq. (26) keeps the
    propeller centres out of).
    """
    data = []
    colours = {0: "#d62728", 1: "#1f77b4", 2: "#2ca02c"}
    for index, (label, plan) in enumerate(plans.items()):
        colour = colours.get(index, "#7f7f7f")
        path = np.asarray(plan["position"])
        data.append({"type": "scatter3d", "mode": "lines", "name": f"{label}: body path",
                     "x": path[:, 0], "y": path[:, 1], "z": path[:, 2],
                     "line": {"color": colour, "width": 6}})
        if plan.get("tube") is not None:
            radius = np.linalg.norm(np.asarray(plan["tube"]), axis=1)
            x, y, z = _tube_rings(path, radius)
            data.append({"type": "scatter3d", "mode": "lines", "name": f"{label}: position tube",
                         "x": x, "y": y, "z": z, "line": {"color": colour, "width": 2},
                         "opacity": 0.5})
        propellers = np.asarray(plan["propellers"])
        for i in range(propellers.shape[2]):
            data.append({"type": "scatter3d", "mode": "lines", "showlegend": i == 0,
                         "legendgroup": f"props{index}", "name": f"{label}: propeller centres",
                         "x": propellers[:, 0, i], "y": propellers[:, 1, i], "z": propellers[:, 2, i],
                         "line": {"color": colour, "width": 2, "dash": "dot"}})
    x, y, z = _sphere(np.asarray(obstacle_centre), obstacle_radius)
    data.append({"type": "surface", "name": "obstacle", "x": x, "y": y, "z": z,
                 "showscale": False, "opacity": 0.6, "colorscale": [[0, "#888"], [1, "#888"]]})
    x, y, z = _sphere(np.asarray(obstacle_centre), obstacle_radius + propeller_radius, 16)
    data.append({"type": "scatter3d", "mode": "lines", "name": "obstacle + propeller radius",
                 "x": np.append(x, np.full((x.shape[0], 1), None), axis=1).ravel(),
                 "y": np.append(y, np.full((y.shape[0], 1), None), axis=1).ravel(),
                 "z": np.append(z, np.full((z.shape[0], 1), None), axis=1).ravel(),
                 "line": {"color": "#555", "width": 1}, "opacity": 0.4})
    layout = {
        "scene": {"xaxis": {"title": {"text": "x [m]"}}, "yaxis": {"title": {"text": "y [m]"}},
                  "zaxis": {"title": {"text": "z [m]"}}, "aspectmode": "data"},
        "margin": {"l": 0, "r": 0, "t": 30, "b": 0},
        "legend": {"x": 0.01, "y": 0.99},
        "title": {"text": "Plans, position tubes (norm of the per-axis radii) and the obstacle"},
    }
    return {"data": data, "layout": layout}
