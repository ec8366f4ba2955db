"""``uplam demo --quick``: every file, the exact metrics.json schema, shared runs."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from uplam.cli.app import app
from uplam.config import UplamConfig
from uplam.demo.variants import VARIANTS, shared_variants, variant_configs

METHODS = {"evidential", "log_odds_softmax", "latest"}
CLASSES = {"drivable", "marking", "sign", "light"}
THINGS = {"sign", "light"}
ERRORS = {"trans", "lat", "long", "yaw_deg"}


# the quick demo takes 30-60 s on 2 cores; every test here reads its outputs
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    import logging

    out = tmp_path_factory.mktemp("demo")
    # without pytest's root handlers, as in a terminal: the command's logging.basicConfig
    # then installs its own, which would print every filter note once more
    with pytest.MonkeyPatch.context() as m:
        m.setattr(logging.getLogger(), "handlers", [])
        result = CliRunner().invoke(app, ["demo", "--quick", "--no-progress", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, result.output


def _number_or_null(value: object) -> bool:
    return value is None or (isinstance(value, float | int) and math.isfinite(value))


def test_quick_demo_writes_every_file(quick_run):
    out, output = quick_run
    for name in (
        "report.md",
        "metrics.json",
        "details.json",
        "config.yaml",
        "fig1_trajectory.png",
        "fig4_localization_error.png",
        "fig5_map_panels.png",
        "fig6_calibration.png",
    ):
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    for table in ("Table II", "Table III", "Table IV", "Table V", "Table VI"):
        assert table in report and table in output  # written and printed
    for png in ("fig1_trajectory.png", "fig4_localization_error.png", "fig5_map_panels.png"):
        assert f"]({png})" in report
    assert "`r10` = `full`" in report
    cfg = UplamConfig.from_yaml(out / "config.yaml")  # the resolved config loads back
    assert cfg.simulation.drive.num_frames == cfg.demo.quick_frames
    assert cfg.localization.num_particles == cfg.demo.quick_particles


def test_quick_demo_metrics_schema_is_exact(quick_run):
    out, _ = quick_run
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) == {"mapping", "localization"}
    assert set(m["mapping"]) == METHODS
    for entry in m["mapping"].values():
        assert set(entry) == {
            "iou", "miou", "pq", "sq", "rq", "center_rmse_m", "center_mae_m", "uece",
        }  # fmt: skip
        assert set(entry["iou"]) == CLASSES
        for key in ("pq", "sq", "rq", "center_rmse_m", "center_mae_m"):
            assert set(entry[key]) == THINGS
        percents = [*entry["iou"].values(), entry["miou"], entry["uece"]]
        percents += [*entry["pq"].values(), *entry["sq"].values(), *entry["rq"].values()]
        assert all(_number_or_null(v) for v in percents)
        assert all(v is None or 0.0 <= v <= 100.0 for v in percents)
        assert entry["miou"] is not None and entry["uece"] is not None
    assert set(m["localization"]) == set(VARIANTS)
    assert set(VARIANTS) == {
        "miou", "regularizer", "uncertainty", "full", "cosine", "accuracy",
        "r1", "r5", "r10", "r15", "r20",
    }  # fmt: skip
    for entry in m["localization"].values():
        assert set(entry) == {"mae", "rmse", "mae_std", "seeds"}
        for key in ("mae", "rmse", "mae_std"):
            assert set(entry[key]) == ERRORS
            assert all(v is not None and v >= 0.0 for v in entry[key].values())
        assert entry["seeds"] == [0]  # quick: the first of evaluation.seeds
        assert entry["mae"]["trans"] <= entry["rmse"]["trans"]
    # the same configuration is one run, reported twice
    assert m["localization"]["r10"] == m["localization"]["full"]


def test_quick_demo_details(quick_run):
    out, _ = quick_run
    d = json.loads((out / "details.json").read_text())
    assert d["shared_runs"] == {"r10": "full"}
    assert d["particle_replay_max_deviation"] < 1e-9  # the replay reproduces the run
    assert d["counts"]["mapping_frames"] == d["counts"]["localization_frames"] == 60
    assert set(d["perception"]["iou"]) == CLASSES
    subsets = d["mapping_cell_subsets"]
    assert set(subsets) == {"evidential", "log_odds_softmax", "latest"}
    for entry in subsets.values():
        assert set(entry) == {"count>=2", "u~<0.5"}
        assert all(0.0 <= v["share"] <= 1.0 and v["cells"] >= 0 for v in entry.values())
    report = (out / "report.md").read_text()
    assert "over the cells measured at least twice" in report


def test_quick_demo_reports_low_overlap_runs_once(quick_run):
    out, output = quick_run
    d = json.loads((out / "details.json").read_text())
    low = [
        (variant, seed)
        for variant, seeds in d["localization_per_seed"].items()
        if variant not in d["shared_runs"]
        for seed, entry in seeds.items()
        if entry["filter_stats"]["low_overlap_updates"] > 0
    ]
    lines = [x for x in output.splitlines() if "localization runs had frames" in x]
    assert len(lines) == (1 if low else 0)
    if low:
        assert lines[0].startswith(f"warning: {len(low)} of the ")
    assert "WARNING uplam" not in output  # no raw log line per filter


def test_shared_variants_follow_the_configuration():
    base = UplamConfig().localization
    assert {k: v for k, v in shared_variants(variant_configs(base)).items() if k != v} == {
        "r10": "full"
    }
    other = base.model_copy(update={"regularizer_r": 5.0})
    shared = shared_variants(variant_configs(other))
    assert {k: v for k, v in shared.items() if k != v} == {"r5": "full"}
    # the other variants differ in a switch, whatever r is
    assert len(set(shared.values())) == len(VARIANTS) - 1
