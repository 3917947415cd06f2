"""Procedural two-season apple orchard scanned by a simulated Velodyne VLP-32C (see docs/sim.md)."""

from orchnet.sim.core import GENERATOR, GENERATOR_VERSION, ScanCaster, simulate

__all__ = ["simulate", "ScanCaster", "GENERATOR", "GENERATOR_VERSION"]
