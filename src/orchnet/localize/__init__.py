"""AMCL localisation on a 2-D orchard map, with ORCHNet (or any descriptor) loop proposals."""

from orchnet.localize.amcl import Amcl, AmclStep
from orchnet.localize.gate import BeliefGate
from orchnet.localize.gridmap import GridMap, band_points, build_map, load_map, save_map, scan_band
from orchnet.localize.odometry import kiss_odometry, poses_to_se2, simulated_odometry
from orchnet.localize.proposals import DescriptorProposer, LoopProposer

__all__ = [
    "Amcl",
    "AmclStep",
    "BeliefGate",
    "DescriptorProposer",
    "GridMap",
    "LoopProposer",
    "band_points",
    "build_map",
    "kiss_odometry",
    "load_map",
    "poses_to_se2",
    "save_map",
    "scan_band",
    "simulated_odometry",
]
