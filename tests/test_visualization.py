"""Figures: class colors, crops and error maps of MapPanels, PNG files."""

from __future__ import annotations

import numpy as np

from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.data import GroundTruthMap
from uplam.evaluation.calibration import calibration_curve
from uplam.geometry import GridWindow
from uplam.localization.errors import frame_errors
from uplam.visualization import (
    MapPanels,
    colorize_classes,
    plot_calibration_curves,
    plot_error_over_time,
    plot_map_panels,
    plot_trajectory_on_map,
)
from uplam.visualization.maps import BACKGROUND_RGB, CORRECT_RGB, UNOBSERVED_RGB, WRONG_RGB


def toy_panels() -> MapPanels:
    gt_win = GridWindow(-5, -5, 30, 30, 0.1)
    gt_cls = np.full((30, 30), VOID_ID, np.uint8)
    gt_cls[5:15] = 0
    gt = GroundTruthMap(gt_win, gt_cls, np.zeros((30, 30), np.int32))
    win = GridWindow(0, 0, 10, 10, 0.1)  # rows 5..14 of the ground truth are rows 0..9 here
    cls = np.zeros((10, 10), np.uint8)
    cls[0, :5] = 1  # wrong
    counts = np.ones((10, 10), np.uint32)
    counts[9] = 0  # unobserved row
    return MapPanels.from_layers(win, cls, np.full((10, 10), 0.2, np.float32), counts, gt)


def test_colorize_uses_the_taxonomy_colors():
    cls = np.array([[0, 1, VOID_ID]], np.uint8)
    rgb = colorize_classes(cls, PAPER_TAXONOMY, np.array([[True, False, True]]))
    assert tuple(rgb[0, 0]) == PAPER_TAXONOMY.classes[0].color
    assert tuple(rgb[0, 1]) == UNOBSERVED_RGB
    assert tuple(rgb[0, 2]) == BACKGROUND_RGB


def test_panels_align_the_ground_truth_and_mark_errors():
    p = toy_panels()
    assert np.all(p.gt_classes == 0) and np.all(p.gt_known)
    err = p.error_rgb()
    assert tuple(err[0, 0]) == WRONG_RGB and tuple(err[0, 7]) == CORRECT_RGB
    assert tuple(err[9, 0]) == UNOBSERVED_RGB
    crop = p.crop((0.5, 0.5), 0.4)  # 4 x 4 cells around cell (5, 5)
    assert crop.window == GridWindow(3, 3, 4, 4, 0.1)
    assert np.array_equal(crop.classes, p.classes[3:7, 3:7])
    outside = p.crop((5.0, 5.0), 0.2)  # beyond the map: nothing observed
    assert not outside.observed.any()


def test_figures_are_png(tmp_path):
    p = toy_panels()
    files = [
        plot_map_panels([("map", p), ("crop", p.crop((0.5, 0.5), 0.6))], PAPER_TAXONOMY,
                        tmp_path / "fig5.png", dpi=40),
        plot_trajectory_on_map(p, PAPER_TAXONOMY, np.zeros((3, 2)), np.ones((3, 2)),
                               [np.zeros((5, 3))], tmp_path / "fig1.png", dpi=40),
    ]  # fmt: skip
    gt = np.zeros((4, 3))
    errs = [frame_errors(gt + np.array([0.1 * s, 0.0, 0.0]), gt) for s in range(3)]
    files.append(plot_error_over_time({"a": errs}, np.arange(4.0), tmp_path / "fig4.png", dpi=40))
    curve = calibration_curve(np.array([0.1, 0.5, 0.9]), np.array([True, True, False]))
    files.append(plot_calibration_curves({"m": curve}, tmp_path / "fig6.png", dpi=40))
    for f in files:
        assert f.read_bytes()[:4] == b"\x89PNG"


def test_figures_leave_the_callers_matplotlib_backend_and_figures_alone(tmp_path):
    import matplotlib

    before = matplotlib.get_backend()
    matplotlib.use("svg")  # a backend of the caller's; the package must not switch it
    import matplotlib.pyplot as plt

    try:
        mine = plt.figure()
        p = toy_panels()
        plot_map_panels([("map", p)], PAPER_TAXONOMY, tmp_path / "fig5.png", dpi=30)
        curve = calibration_curve(np.array([0.1, 0.5, 0.9]), np.array([True, True, False]))
        plot_calibration_curves({"m": curve}, tmp_path / "fig6.png", dpi=30)
        assert matplotlib.get_backend() == "svg"
        assert plt.get_fignums() == [mine.number]  # none of the package's figures in pyplot
        plt.close(mine)
    finally:
        matplotlib.use(before)
