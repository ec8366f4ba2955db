"""``uplam map`` on 5 real KITTI frames: real networks, kiss-icp poses, map files (slow)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("torch")
pytest.importorskip("kiss_icp")

from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.cli.app import app
from uplam.mapping import PanopticMap

DRIVE = "data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync"


@pytest.mark.slow
def test_uplam_map_on_five_real_frames(shared_dir, tmp_path) -> None:
    weights = shared_dir / "weights"
    out = tmp_path / "run"
    spec = (
        f"twinlitenet:{weights / 'twinlitenet_bdd100k_best.pth'},"
        f"espnetv2:{weights / 'espnetv2_s2.0_cityscapes_1024x512.pth'}"
    )
    args = ["map", str(shared_dir / DRIVE), "--dataloader", "kitti", "--perception", spec]
    args += ["--poses", "kiss-icp", "--stop", "5", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    for name in ("map.npz", "panoptic.png", "uncertainty.png", "landmarks.csv", "summary.json"):
        assert (out / name).is_file(), name
    info = json.loads((out / "poses_kiss_icp.json").read_text())
    assert "not ground truth" in info["kind"] and info["frames"] == 78

    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 5 and summary["points"]["integrated"] > 10_000
    pmap = PanopticMap.load(out / "map.npz")
    layers = pmap.layers("evidential", probabilities=False)
    observed = layers.observed
    assert observed.sum() > 3_000
    classes = layers.classes[observed]
    drivable, marking = PAPER_TAXONOMY.id_of("drivable"), PAPER_TAXONOMY.id_of("marking")
    assert (classes == drivable).mean() > 0.8  # the road dominates what is seen
    assert (classes == marking).sum() > 50  # the ego lane's lines
    assert not np.any(classes == VOID_ID)
    u = layers.uncertainty[observed]
    assert np.all((u >= 0) & (u <= 1))
    # the ego lane between the first visible ground (~4.5 m) and the car ahead (~11 m) is
    # drivable or marking in the map
    xy = np.array([[x, y] for x in np.arange(7.5, 10.0, 0.1) for y in np.arange(-1.0, 1.0, 0.1)])
    rows, cols, inside = layers.window.rows_cols(xy)
    ahead = layers.classes[rows[inside], cols[inside]]
    seen = ahead != VOID_ID
    assert seen.mean() > 0.6 and np.isin(ahead[seen], [drivable, marking]).mean() > 0.95
    with (out / "landmarks.csv").open() as handle:
        header = next(csv.reader(handle))
    assert header[:3] == ["id", "class_id", "class"]
