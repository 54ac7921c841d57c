"""Robust trajectory optimisation for any robot (Sect. VI, eqs. 25-27)."""
