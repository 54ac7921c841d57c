"""Configuration shared by the Tilthex studies (resolved scenario tables -> library objects)."""

from __future__ import annotations

from ..robots.tilthex.model import TilthexGains

__all__ = ["gains_from"]


def gains_from(scenario: dict) -> TilthexGains:
    """The controller gains of a resolved scenario's ``[controller]`` table: the triple
    real poles of :meth:`TilthexGains.critically_damped` (rad/s)."""
    return TilthexGains.critically_damped(**scenario["controller"])
