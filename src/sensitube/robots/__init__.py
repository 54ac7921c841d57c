"""Robot models for sensitube; :mod:`sensitube.robots.tilthex` is the paper's case study,
:mod:`sensitube.robots.quadrotor` a standard quadrotor and :mod:`sensitube.robots.urdf`
any fixed-base URDF arm (its adam-robotics dependency is imported when a system is made)."""

from . import quadrotor, tilthex, urdf
from .quadrotor import make_system as make_quadrotor_system
from .tilthex import (
    TilthexGains,
    TilthexModel,
    make_system as make_tilthex_system,
)
from .urdf import make_ur5_system, make_urdf_system

__all__ = ["TilthexGains", "TilthexModel", "make_quadrotor_system", "make_tilthex_system",
           "make_ur5_system", "make_urdf_system", "quadrotor", "tilthex", "urdf"]
