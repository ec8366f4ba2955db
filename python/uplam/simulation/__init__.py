"""The synthetic town drive: the package's built-in dataset with exact ground truth.

``SyntheticDrive(config, seed)`` generates a town (roads with lanes and markings, curbs,
sidewalks, bike paths, parking bays, buildings, parked cars, trees, traffic signs and lights),
a 10 Hz drive through it, and per frame a LiDAR scan, a camera image with ground-truth
labels and a simulated evidential perception. docs/simulation.md describes the models.
"""

from uplam.simulation.drive import SimulatedFrame, SyntheticDrive
from uplam.simulation.materials import MATERIALS, Material
from uplam.simulation.trajectory import Trajectory, generate_trajectory
from uplam.simulation.world import World, generate_world

__all__ = [
    "MATERIALS",
    "Material",
    "SimulatedFrame",
    "SyntheticDrive",
    "Trajectory",
    "World",
    "generate_trajectory",
    "generate_world",
]
