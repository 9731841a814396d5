"""Immutable descriptions: the robot (URDF -> Pinocchio), the scenario, mode dynamics, the hybrid system."""
