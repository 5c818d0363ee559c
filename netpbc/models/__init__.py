"""Agent models: the built-in library, models from a Lagrangian, and MuJoCo MJCF (or URDF) models.

All models describe one agent (``q, v: (n,)``) and share the interface of
:class:`~netpbc.models.base.Model`: ``dim``, ``mass(q)``, ``coriolis(q, v)``,
``coriolis_times(q, v, w)``, ``gravity(q)``.
"""

from .base import Model, solve_spd
from .checks import ModelReport, check_model
from .lagrangian import LagrangianModel, from_lagrangian
from .library import Pendulum, PointMass, TwoLinkArm
from .mjcf import MJCFError, MJCFModel, from_mjcf, stack_mjcf
from .urdf import from_urdf
from .welded import merge_welded_bodies

__all__ = [
    "Model",
    "ModelReport",
    "LagrangianModel",
    "MJCFError",
    "MJCFModel",
    "Pendulum",
    "PointMass",
    "TwoLinkArm",
    "check_model",
    "from_lagrangian",
    "from_mjcf",
    "from_urdf",
    "merge_welded_bodies",
    "solve_spd",
    "stack_mjcf",
]
