"""Integrators: optical depth along each ray (stage 3 of the pipeline), as RayTau.

``walk``      the thesis walk (tree neighbours, trapezoids);
``overlaps``  which kernels each ray crosses (HEALPix descent, rings, neighbour blocks), for the exact integrators;
``pixel_tables`` the HEALPix tables those searches read;
``sweep``     exact kernel columns sampled along whole rays (``trace_exact``);
``reads``     exact kernel columns at the radii an interpolation reads (``trace_exact_at``);
``columns``   the inputs they share (column weights, ray ends).
"""
from .base import RayTau, END_FREE, END_TAU_MAX, END_SHADOW

__all__ = ["RayTau", "END_FREE", "END_TAU_MAX", "END_SHADOW"]
