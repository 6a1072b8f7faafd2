"""The simulated cell: pybullet physics, pinocchio kinematics, a simulated RGB-D camera."""

from app.sim.cell import SimCell, SimConfig

__all__ = ["SimCell", "SimConfig"]
