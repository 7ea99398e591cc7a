"""Integrators: optical depth along each ray (stage 3 of the pipeline)."""
from .base import RayTau, END_FREE, END_TAU_MAX, END_SHADOW

__all__ = ["RayTau", "END_FREE", "END_TAU_MAX", "END_SHADOW"]
