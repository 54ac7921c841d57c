"""Observers: the momentum-based residual-wrench observer."""
