"""Fig. 2: position trajectories of the perturbed runs against the three tubes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_case"]

_LABELS = {
    "proposed": "proposed, Π + Ψ (Fig. 2a)",
    "without_initial_state": "without Ψ (Fig. 2b)",
    "legacy": "legacy radius [11] (Fig. 2c)",
    "legacy_position_ellipsoid": "legacy [11], position ellipsoid",
}
_AXES = ("x", "y", "z")
_SHOWN_RUNS = 150
#: Deviations below this (m) are drawn linearly, above it logarithmically: the tubes
#: span 0.15 m at t = 0 down to tenths of a millimetre once the initial error has decayed.
_LINEAR_BELOW_M = 1e-4


def plot_case(result, path: Path, title: str = "") -> None:
    """3 x 4 panels: rows are the position axes, columns the tube kinds.

    Each panel shows the deviation of the runs from the nominal, ``q_i(t) - q_{n,i}(t)``,
    with the tube ``±α_i(t)``, on a symmetric-log axis; runs that leave the tube are red.
    """
    t = result.nominal.t
    centre = result.nominal.q[:, : len(_AXES)]
    deviation = result.samples_q - centre
    shown = deviation[:_SHOWN_RUNS]
    figure, axes = plt.subplots(3, len(result.tubes), figsize=(4.3 * len(result.tubes), 8.5),
                                sharex=True, sharey="row")
    for column, (kind, radius) in enumerate(result.tubes.items()):
        outside = np.any(np.abs(shown) > radius * (1 + 1e-9) + 1e-12, axis=(1, 2))
        for row, name in enumerate(_AXES):
            axis = axes[row, column]
            for run, out in zip(shown[:, :, row], outside):
                axis.plot(t, run, color="tab:red" if out else "tab:blue",
                          alpha=0.5 if out else 0.15, lw=0.6)
            axis.plot(t, radius[:, row], "k--", lw=1.3, label="tube ±α")
            axis.plot(t, -radius[:, row], "k--", lw=1.3)
            axis.axhline(0.0, color="k", lw=0.8, label="nominal")
            if row == 0:
                inside = sum(
                    np.all(np.abs(deviation) <= radius * (1 + 1e-9) + 1e-12, axis=(1, 2)))
                axis.set_title(f"{_LABELS[kind]}\n{inside}/{len(deviation)} runs inside")
            axis.set_yscale("symlog", linthresh=_LINEAR_BELOW_M)
            if column == 0:
                axis.set_ylabel(f"{name} − {name}$_n$ [m] (symlog)")
            if row == 2:
                axis.set_xlabel("t [s]")
            axis.grid(alpha=0.3)
    axes[0, 0].plot([], [], color="tab:blue", lw=0.8, label=f"runs inside (first {len(shown)})")
    axes[0, 0].plot([], [], color="tab:red", lw=0.8, label="runs leaving the tube")
    axes[0, 0].legend(loc="upper right", fontsize=7)
    figure.suptitle(title or "Position deviation from the nominal and sensitivity tubes")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
