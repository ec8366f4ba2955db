"""Figures of maps, trajectories, localization errors and calibration (matplotlib, Agg).

- :func:`colorize_classes`: class raster -> RGB image with the taxonomy's colors;
- :func:`plot_map_panels`: ground truth / predicted / uncertainty / error map (paper Fig. 5);
- :func:`plot_trajectory_on_map`: map, trajectories and particle clouds (paper Fig. 1);
- :func:`plot_error_over_time`: localization error per frame of two variants (paper Fig. 4);
- :func:`plot_calibration_curves`: accuracy vs confidence per aggregator (paper Fig. 6).

matplotlib is imported when a figure is drawn, not when this package is imported.
"""

from uplam.visualization.maps import (
    MapPanels,
    colorize_classes,
    plot_map_panels,
    plot_trajectory_on_map,
)
from uplam.visualization.plots import plot_calibration_curves, plot_error_over_time

__all__ = [
    "MapPanels",
    "colorize_classes",
    "plot_calibration_curves",
    "plot_error_over_time",
    "plot_map_panels",
    "plot_trajectory_on_map",
]
