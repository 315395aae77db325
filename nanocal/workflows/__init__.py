"""Workflows: calibration and the virtual rig, built from analysis calls in memory."""

__all__ = []
