"""Simulation layer: compiled kernels, discretisation, the plant and the controller."""

__all__ = []
