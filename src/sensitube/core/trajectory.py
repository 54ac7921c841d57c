r"""Trajectories along a time grid, and the sensitivities of outputs (eqs. 6 and 27).

Arrays are time-major: ``(N+1, rows, cols)``; a batch adds a leading axis.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["Trajectory", "OutputSensitivity", "output_sensitivity"]


@dataclass(frozen=True)
class Trajectory:
    r"""The closed loop along a grid ``t (N+1,)``, with optional sensitivities.

    Attributes
    ----------
    t : (N+1,) grid times in seconds.
    q, xi, u : states ``(N+1, n_q)``, controller states ``(N+1, n_xi)``, inputs ``(N+1, n_u)``
        (with a leading batch axis for batched simulations).
    p, p_controller : plant and controller parameters of the run.
    Pi, Psi : ``dq/dp (N+1, n_q, n_p)`` (eq. 4) and ``dq/dq0 (N+1, n_q, n_q)`` (eq. 7).
    Theta, Phi : ``du/dp (N+1, n_u, n_p)`` (eq. 5) and ``du/dq0 (N+1, n_u, n_q)`` (eq. 9).
    Pi_xi, Psi_xi : the controller-state sensitivities (eqs. 5 and 11).
        The sensitivities are ``None`` for trajectories from ``simulate``.
    state_hessian, xi_hessian, input_hessian : second-order sensitivities
        :math:`\partial^2 q/\partial\gamma_a\partial\gamma_b` ``(N+1, n_q, m, m)``, likewise
        for :math:`\xi` and :math:`u`, over the ``m`` tracked columns of
        :math:`\gamma = (p, q_0)` whose indices are ``hessian_columns (m,)`` (parameters
        ``0 .. n_p-1``, then initial states); symmetric in the last two axes; memory
        :math:`O(n_x m^2)` per step. Set by ``propagate(..., order=2)``, else ``None``.
        :meth:`hessian` expands a block to all of γ.
    reference_stages : ``(N, 3 n_r)`` stage references the trajectory was propagated
        with (see ``ClosedLoopSystem.reference_stages``; set by ``propagate``), which
        the per-step linearisation of :mod:`sensitube.core.signals` needs.
    """

    t: np.ndarray
    q: np.ndarray
    xi: np.ndarray
    u: np.ndarray
    p: np.ndarray
    p_controller: np.ndarray
    Pi: np.ndarray | None = None
    Psi: np.ndarray | None = None
    Theta: np.ndarray | None = None
    Phi: np.ndarray | None = None
    Pi_xi: np.ndarray | None = None
    Psi_xi: np.ndarray | None = None
    state_hessian: np.ndarray | None = None
    xi_hessian: np.ndarray | None = None
    input_hessian: np.ndarray | None = None
    hessian_columns: np.ndarray | None = None
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    parameter_names: tuple[str, ...] = ()
    reference_stages: np.ndarray | None = None

    @property
    def dt(self) -> float:
        """The grid step in seconds."""
        return float(self.t[1] - self.t[0])

    @property
    def n_steps(self) -> int:
        return self.t.size - 1

    @property
    def has_sensitivities(self) -> bool:
        return self.Pi is not None

    @property
    def order(self) -> int:
        """The order of the sensitivities it carries: 0 (``simulate``), 1 or 2."""
        if not self.has_sensitivities:
            return 0
        return 2 if self.state_hessian is not None else 1

    def hessian(self, name: str = "state") -> np.ndarray:
        """The second-order sensitivities ``name`` (``"state"``, ``"xi"`` or ``"input"``)
        over all of γ, ``(N+1, rows, n_gamma, n_gamma)``, zero in the untracked columns."""
        self.require_second_order("Trajectory.hessian")
        compact = {"state": self.state_hessian, "xi": self.xi_hessian,
                   "input": self.input_hessian}[name]
        n_gamma = self.Pi.shape[-1] + self.Psi.shape[-1]
        full = np.zeros(compact.shape[:2] + (n_gamma, n_gamma))
        columns = self.hessian_columns
        full[:, :, columns[:, None], columns[None, :]] = compact
        return full

    def require_second_order(self, purpose: str) -> None:
        """A ValueError unless the trajectory carries second-order sensitivities."""
        self.require_sensitivities(purpose)
        if self.state_hessian is None:
            raise ValueError(
                f"{purpose} with order=2 needs a trajectory with second-order sensitivities: "
                "use system.propagate(..., order=2)")

    def require_sensitivities(self, purpose: str) -> None:
        if not self.has_sensitivities:
            raise ValueError(
                f"{purpose} needs a trajectory with sensitivities: use system.propagate(...), "
                "not system.simulate(...)"
            )


@dataclass(frozen=True)
class OutputSensitivity:
    r"""An output ``y = f_y(q, p)`` along a trajectory, with its sensitivities.

    ``Pi_y = df_y/dq Pi + df_y/dp`` (eq. 6) and ``Psi_y = df_y/dq Psi`` (eq. 27 with
    Γ = [Π Ψ]); shapes ``y (N+1, n_y)``, ``Pi_y (N+1, n_y, n_p)``, ``Psi_y (N+1, n_y, n_q)``.
    On a trajectory of ``propagate(..., order=2)`` also ``hessian (N+1, n_y, m, m)``,
    :math:`\partial^2 y/\partial\gamma_a\partial\gamma_b` over the trajectory's
    ``hessian_columns`` (the chain rule twice: :math:`f_{y,q} \partial^2 q/\partial\gamma^2
    + Z^T f_{y,zz} Z` with :math:`z = (q, p)`, :math:`Z = \partial z/\partial\gamma`).
    """

    y: np.ndarray
    Pi_y: np.ndarray | None
    Psi_y: np.ndarray | None
    hessian: np.ndarray | None = None
    hessian_columns: np.ndarray | None = None


def _output_expression(output: Callable, n_q: int, n_p: int):
    q, p = ca.SX.sym("q", n_q), ca.SX.sym("p", n_p)
    y = output(q, p)
    if isinstance(y, (list, tuple)):
        y = ca.vertcat(*y)
    if not isinstance(y, (ca.SX, ca.DM)):
        raise TypeError(f"output must return a CasADi column vector, got {type(y).__name__}")
    return q, p, ca.vec(ca.SX(y))


def output_function(output: Callable, n_q: int, n_p: int) -> ca.Function:
    """``(q, p) -> (y, dy/dq, dy/dp)`` from a CasADi-traceable ``output(q, p)``."""
    q, p, y = _output_expression(output, n_q, n_p)
    return ca.Function("output", [q, p], [y, ca.jacobian(y, q), ca.jacobian(y, p)])


def _output_second_derivatives(output: Callable, n_q: int, n_p: int) -> ca.Function:
    """``(q, p) -> d/dz vec(dy/dz)`` ``(n_y (n_q + n_p), n_q + n_p)``, ``z = (q, p)``."""
    q, p, y = _output_expression(output, n_q, n_p)
    z = ca.vertcat(q, p)
    return ca.Function("output_hessian", [q, p], [ca.jacobian(ca.vec(ca.jacobian(y, z).T), z)])


def _second_order_output(trajectory: Trajectory, output: Callable, dy_dq: np.ndarray,
                         n_y: int) -> np.ndarray:
    r""":math:`\partial^2 y/\partial\gamma^2 = f_{y,q}\,\partial^2 q/\partial\gamma^2 +
    Z^T f_{y,zz} Z` ``(N+1, n_y, m, m)`` over ``trajectory.hessian_columns``."""
    q = np.asarray(trajectory.q)
    steps, n_q = q.shape
    n_p = np.asarray(trajectory.p).shape[-1]
    columns = trajectory.hessian_columns
    # Z = dz/dgamma over the tracked columns: (dq/dgamma; dp/dgamma).
    Z = np.zeros((steps, n_q + n_p, columns.size))
    Z[:, :n_q] = np.concatenate([trajectory.Pi, trajectory.Psi], axis=-1)[..., columns]
    parameters = np.flatnonzero(columns < n_p)
    Z[:, n_q + columns[parameters], parameters] = 1.0
    second = _output_second_derivatives(output, n_q, n_p).map(steps)
    P = np.broadcast_to(np.asarray(trajectory.p), (steps, n_p))
    F = np.array(second(q.T, P.T)).reshape(n_y, n_q + n_p, steps, n_q + n_p)
    F = F.transpose(2, 0, 1, 3)  # (N+1, n_y, z, z)
    hessian = np.einsum("kza,kizw,kwb->kiab", Z, F, Z, optimize=True)
    hessian += np.einsum("kiq,kqab->kiab", dy_dq, trajectory.state_hessian, optimize=True)
    return 0.5 * (hessian + hessian.transpose(0, 1, 3, 2))


def output_sensitivity(trajectory: Trajectory, output: Callable) -> OutputSensitivity:
    """Evaluate ``y = output(q, p)`` along ``trajectory`` and, when it has them, its
    sensitivities (eq. 6).

    Parameters
    ----------
    trajectory : Trajectory
        From ``propagate`` (gives ``Pi_y``, ``Psi_y``) or ``simulate`` (``y`` only;
        batched trajectories give ``y (B, N+1, n_y)``).
    output : callable ``(q, p) -> y``
        CasADi-traceable; ``p`` is the plant parameter vector of the run.
    """
    q = np.asarray(trajectory.q)
    n_q, n_p = q.shape[-1], np.asarray(trajectory.p).shape[-1]
    function = output_function(output, n_q, n_p)
    lead = q.shape[:-1]
    count = int(np.prod(lead))
    P = np.broadcast_to(np.asarray(trajectory.p)[..., None, :] if q.ndim == 3
                        else np.asarray(trajectory.p), lead + (n_p,)).reshape(count, n_p)
    y, dy_dq, dy_dp = function.map(count)(q.reshape(count, n_q).T, P.T)
    y = np.array(y).T
    n_y = y.shape[1]
    if not trajectory.has_sensitivities or q.ndim != 2:
        return OutputSensitivity(y.reshape(lead + (n_y,)), None, None)
    dy_dq = np.array(dy_dq).reshape(n_y, count, n_q).transpose(1, 0, 2)
    dy_dp = np.array(dy_dp).reshape(n_y, count, n_p).transpose(1, 0, 2)
    second = trajectory.state_hessian is not None
    return OutputSensitivity(
        y=y,
        Pi_y=dy_dq @ trajectory.Pi + dy_dp,
        Psi_y=dy_dq @ trajectory.Psi,
        hessian=_second_order_output(trajectory, output, dy_dq, n_y) if second else None,
        hessian_columns=trajectory.hessian_columns if second else None,
    )
