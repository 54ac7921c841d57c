"""Robot models for sensitube; :mod:`sensitube.robots.tilthex.model` is the paper's case study."""

from . import tilthex
from .tilthex import (
    TilthexGains,
    TilthexModel,
    make_system as make_tilthex_system,
)

__all__ = ["TilthexGains", "TilthexModel", "make_tilthex_system", "tilthex"]
