"""RopeCPD: teach robots rope manipulation by demonstration, on nonrigid coherent point drift."""

from .cpd import (
    ESTEP_TOL,
    KERNEL_TOL,
    Posterior,
    Registration,
    RigidRegistration,
    estep_cells,
    estep_dense,
    gaussian_kernel,
    initial_sigma2,
    register,
    register_rigid,
)
from .initialize import ChainFit, find_chain
from .planner import Decision, Planner
from .similarity import (
    TableAlignment,
    TableRegistration,
    TemplateSet,
    align_on_table,
    register_on_table,
    similarity,
)
from .task import Scenario, Sync, Trajectory, TrajectorySamples, Waypoint
from .tracker import DepthImage, FitQuality, Tracker, TrackerConfig
from .warp import orth, warp_poses, warp_trajectory, warped_grid

__all__ = [
    "ESTEP_TOL",
    "KERNEL_TOL",
    "Posterior",
    "RigidRegistration",
    "Registration",
    "estep_dense",
    "estep_cells",
    "gaussian_kernel",
    "initial_sigma2",
    "register",
    "register_rigid",
    "ChainFit",
    "find_chain",
    "DepthImage",
    "FitQuality",
    "Tracker",
    "TrackerConfig",
    "Decision",
    "Planner",
    "TableAlignment",
    "TableRegistration",
    "TemplateSet",
    "align_on_table",
    "register_on_table",
    "similarity",
    "Scenario",
    "Sync",
    "Trajectory",
    "TrajectorySamples",
    "Waypoint",
    "orth",
    "warp_poses",
    "warp_trajectory",
    "warped_grid",
]
__version__ = "0.1.0"
