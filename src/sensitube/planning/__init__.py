"""Robust trajectory optimisation for any robot (Sect. VI, eqs. 25-27)."""

from .problem import PlanNotConverged

__all__ = ["PlanNotConverged"]
