"""RopeCPD: teach robots rope manipulation by demonstration, on nonrigid coherent point drift."""

from .cpd import (
    ESTEP_TOL,
    KERNEL_TOL,
    Posterior,
    RigidRegistration,
    Registration,
    estep_dense,
    estep_truncated,
    gaussian_kernel,
    initial_sigma2,
    register,
    register_rigid,
)

__all__ = [
    "ESTEP_TOL",
    "KERNEL_TOL",
    "Posterior",
    "RigidRegistration",
    "Registration",
    "estep_dense",
    "estep_truncated",
    "gaussian_kernel",
    "initial_sigma2",
    "register",
    "register_rigid",
]
__version__ = "0.1.0"
