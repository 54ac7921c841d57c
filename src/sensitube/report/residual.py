"""Figures of the residual study (Sect. V-B): W_residual(t) with its bounds, and Fig. 3."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator  # noqa: E402

__all__ = ["plot_calibration", "plot_tubes", "plot_flight_grid"]

_AXES = ("x", "y", "z")
_COMPONENTS = (("$W_{f,x}$", "N"), ("$W_{f,y}$", "N"), ("$W_{f,z}$", "N"),
               (r"$W_{\tau,x}$", "N m"), (r"$W_{\tau,y}$", "N m"), (r"$W_{\tau,z}$", "N m"))
_TUBE_LABELS = {"with_residual": "mass + $W_{residual}$ + initial state (Fig. 3a)",
                "without_residual": "mass + initial state, no $W_{residual}$ (Fig. 3b)",
                "time_varying_residual": "mass + initial state + time-varying\n"
                                         "$|W_j(t)| \\leq b_j$ (diagnostic, not in the paper)"}
_SHORT_LABELS = {"with_residual": "with W", "without_residual": "without W",
                 "time_varying_residual": "time-varying W"}
_STYLES = {"with_residual": ("tab:red", "--"), "without_residual": ("tab:gray", ":"),
           "time_varying_residual": ("tab:green", "-.")}
_MM = 1000.0
#: Linear part of the symmetric-log deviation axis (mm): the tubes span 5 mm at t = 0
#: (the initial-position bound) and ~0.1 mm mid-flight.
_LINEAR_MM = 0.1


def plot_calibration(calibration, path: Path) -> None:
    """2 x 3 panels, one per component of W_residual: the observer's estimate on every
    calibration flight (solid), the truth's actual residual (thin dotted) and the
    identified bounds +-max|W_i| (dashed)."""
    t = calibration.t
    colours = plt.get_cmap("tab10")
    figure, axes = plt.subplots(2, 3, figsize=(14, 7), sharex=True)
    for c, (name, unit) in enumerate(_COMPONENTS):
        axis = axes.flat[c]
        for j, (estimate, true) in enumerate(zip(calibration.estimates, calibration.true)):
            for k in range(estimate.shape[0]):
                label = f"calibration {j}" if k == 0 else None
                axis.plot(t, estimate[k, :, c], color=colours(j), lw=1.0, alpha=0.85, label=label)
                axis.plot(t, true[k, :, c], color=colours(j), lw=0.6, ls=":", alpha=0.8)
        bound = calibration.bounds[c]
        axis.axhline(bound, color="tab:red", ls="--", lw=1.3, label="bound ±max|Ŵ|")
        axis.axhline(-bound, color="tab:red", ls="--", lw=1.3)
        axis.set_title(f"{name}: bound {bound:.3g} {unit}")
        axis.set_ylabel(f"{name} [{unit}]")
        axis.grid(alpha=0.3)
        if c >= 3:
            axis.set_xlabel("t [s]")
    axes.flat[0].plot([], [], color="k", lw=0.6, ls=":", label="true residual (truth model)")
    axes.flat[0].legend(loc="best", fontsize=7)
    figure.suptitle("Momentum observer on the calibration flights: estimated $W_{residual}(t)$ "
                    "(force world frame, torque body frame)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _flight_label(flight: dict) -> str:
    return f"{1000 * flight['mass_offset_kg']:+.0f} g"


def _tube_lines(axis, t, radius, kind, label=None) -> None:
    colour, style = _STYLES[kind]
    axis.plot(t, _MM * radius, style, color=colour, lw=1.4, label=label)
    axis.plot(t, -_MM * radius, style, color=colour, lw=1.4)


def _deviation_axis(axis, row: int, column: int, name: str) -> None:
    axis.set_yscale("symlog", linthresh=_LINEAR_MM, linscale=0.6)
    ticks = [-10.0, -3.0, -1.0, -0.3, -0.1, 0.0, 0.1, 0.3, 1.0, 3.0, 10.0]
    axis.yaxis.set_major_locator(FixedLocator(ticks))
    axis.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axis.yaxis.set_minor_locator(NullLocator())
    axis.grid(alpha=0.3)
    if column == 0:
        axis.set_ylabel(f"{name} − {name}$_n$ [mm] (symlog)")
    if row == 2:
        axis.set_xlabel("t [s]")


def plot_tubes(result, path: Path) -> None:
    """3 x K panels in the spirit of Fig. 3: rows are x, y, z, columns the tubes (with
    W_residual, Fig. 3a; without, Fig. 3b; the time-varying-residual diagnostic). Each
    flight's deviation from the nominal (mm, symmetric-log axis) against the tube
    +-alpha; flights that leave a tube are drawn thicker and marked OUT in the legend."""
    t = result.t
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, len(result.flights)))
    figure, axes = plt.subplots(3, len(result.tubes), figsize=(5.6 * len(result.tubes), 9.5),
                                sharex=True, sharey="row", squeeze=False)
    for column, (kind, radius) in enumerate(result.tubes.items()):
        for row, name in enumerate(_AXES):
            axis = axes[row, column]
            for i, flight in enumerate(result.flights):
                inside = flight[f"inside_{kind}"]
                verdict = ("inside" if inside
                           else f"OUT (worst ratio {flight[f'worst_ratio_{kind}']:.2f})")
                axis.plot(t, _MM * result.deviation[i, :, row], color=colours[i],
                          lw=0.9 if inside else 1.6,
                          label=f"{_flight_label(flight)}: {verdict}" if row == 0 else None)
            _tube_lines(axis, t, radius[:, row], kind, "tube ±α" if row == 0 else None)
            _deviation_axis(axis, row, column, name)
            if row == 0:
                count = sum(f[f"inside_{kind}"] for f in result.flights)
                axis.set_title(f"{_TUBE_LABELS[kind]}\n{count}/{len(result.flights)} flights inside",
                               fontsize=10)
                axis.legend(loc="upper right", fontsize=7, framealpha=0.6)
    figure.suptitle("Truth-model flights (controller mass offsets): position deviation from "
                    "the nominal and sensitivity tubes")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_flight_grid(result, path: Path) -> None:
    """3 x F panels: each flight (columns) per axis (rows), its deviation from the
    nominal (mm, symmetric-log axis) with every tube."""
    t = result.t
    n = len(result.flights)
    figure, axes = plt.subplots(3, n, figsize=(3.5 * n + 1, 9), sharex=True, sharey="row",
                                squeeze=False)
    for i, flight in enumerate(result.flights):
        for row, name in enumerate(_AXES):
            axis = axes[row, i]
            first = (row, i) == (0, 0)
            axis.plot(t, _MM * result.deviation[i, :, row], color="tab:blue", lw=1.2,
                      label="flight" if first else None)
            for kind, radius in result.tubes.items():
                _tube_lines(axis, t, radius[:, row], kind,
                            f"tube, {_SHORT_LABELS[kind]}" if first else None)
            _deviation_axis(axis, row, i, name)
        verdict = "\n".join(
            f"{_SHORT_LABELS[kind]}: {'in' if flight[f'inside_{kind}'] else 'OUT'} "
            f"({flight[f'worst_ratio_{kind}']:.2f})" for kind in result.tubes)
        axes[0, i].set_title(f"controller mass {_flight_label(flight)}\n{verdict}", fontsize=9)
    axes[0, 0].legend(loc="lower right", fontsize=7)
    figure.suptitle("Each flight against the tubes (worst ratio |deviation| / α in brackets)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
