"""What ``uplam demo`` writes: ``metrics.json``, ``details.json``, figures, ``report.md``,
``config.yaml``; and the tables printed with rich.

``metrics.json`` holds exactly the schema of the evaluation protocol (docs/evaluation.md):
``{"mapping": {METHOD: {...}}, "localization": {VARIANT: {...}}}``, IoU / PQ / SQ / RQ / uECE
in percent, distances in meters, yaw in degrees, ``null`` where a value is undefined (e.g. PQ
of a class without instances). Everything else (pixel metrics of Table II, instance counts,
evaluated cells, which variants share a run, timings) goes to ``details.json``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uplam.demo.pipeline import METHODS, DemoResult
from uplam.demo.variants import ABLATION_TABLE, REGULARIZER_TABLE, VARIANTS, WEIGHT_TABLE
from uplam.evaluation.localization import localization_entry
from uplam.io.atomic import atomic_write_text
from uplam.visualization import (
    MapPanels,
    plot_calibration_curves,
    plot_error_over_time,
    plot_map_panels,
    plot_trajectory_on_map,
)

MAPPING_KEYS: tuple[str, ...] = (
    "iou",
    "miou",
    "pq",
    "sq",
    "rq",
    "center_rmse_m",
    "center_mae_m",
    "uece",
)
"""Keys of one ``metrics.json`` mapping entry (a subset of ``MapScores.to_dict()``)."""

METHOD_LABELS: dict[str, str] = {
    "latest": "Latest perception",
    "log_odds_softmax": "Log-odds-softmax",
    "evidential": "Evidential (ours)",
}

FIGURES: dict[str, str] = {
    "fig5": "fig5_map_panels.png",
    "fig1": "fig1_trajectory.png",
    "fig4": "fig4_localization_error.png",
    "fig6": "fig6_calibration.png",
}


def build_metrics(result: DemoResult) -> dict[str, Any]:
    """The ``metrics.json`` object of a run."""
    mapping = {}
    for key in METHODS:
        full = result.mapping[key].to_dict()
        mapping[key] = {k: full[k] for k in MAPPING_KEYS}
    localization = {}
    for key in VARIANTS:
        runs = result.runs[key]
        summaries = [r.summary for r in runs]
        if any(s is None for s in summaries):
            raise ValueError(f"variant {key}: a run has no errors (no reference poses)")
        localization[key] = localization_entry(summaries, [r.seed for r in runs])  # type: ignore[arg-type]
    return {"mapping": mapping, "localization": localization}


def build_details(result: DemoResult) -> dict[str, Any]:
    """``details.json``: what ``metrics.json`` leaves out."""
    cfg = result.config
    per_seed = {
        key: {
            str(r.seed): None
            if r.summary is None
            # the filter's counters beside the errors: e.g. low_overlap_updates, the frames
            # whose particles compared under localization.low_overlap_fraction of the local map
            else {**r.summary.to_dict(), "filter_stats": r.stats.to_dict()}
            for r in result.runs[key]
        }
        for key in VARIANTS
    }
    return {
        "units": {"iou_pq_sq_rq_uece": "percent", "distances": "m", "yaw": "deg"},
        "simulation_seed": cfg.simulation.seed,
        "localization_drive": {
            "sensor_seed": cfg.simulation.seed + cfg.demo.localization_sensor_seed_offset,
            "time_offset_s": cfg.simulation.drive.time_offset_s
            + cfg.demo.localization_time_offset_s,
        },
        "counts": result.counts,
        "mapping_full": {k: v.to_dict() for k, v in result.mapping.items()},
        "perception": result.perception.to_dict(),
        "instance_footprint_coverage": result.instance_coverage,
        "mapping_cell_subsets": {
            key: {sub.name: sub.to_dict() for sub in subs}
            for key, subs in result.mapping_subsets.items()
        },
        "shared_runs": {k: v for k, v in result.shared.items() if k != v},
        "localization_per_seed": per_seed,
        "particle_replay_max_deviation": result.replay_max_deviation,
        "timings_s": result.timings,
    }


# ------------------------------------------------------------------------------------------
# tables: one list of rows per paper table, used by report.md and the rich output


def _f(value: float | None, digits: int = 1) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def perception_table(details: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table II: pixel PQ / SQ / RQ / IoU per class (percent)."""
    p = details["perception"]
    head = ["Class", "PQ", "SQ", "RQ", "IoU"]
    rows = [
        [name, _f(p["pq"][name]), _f(p["sq"][name]), _f(p["rq"][name]), _f(p["iou"][name])]
        for name in p["iou"]
    ]
    rows.append(["mean", "", "", "", _f(p["miou"])])
    return head, rows


def mapping_table(metrics: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table III: per aggregator IoU / PQ / center RMSE, MAE / mIoU / uECE."""
    head = [
        "Aggregation",
        "Drivable IoU",
        "Marking IoU",
        "Sign IoU",
        "Sign PQ",
        "Sign RMSE",
        "Sign MAE",
        "Light IoU",
        "Light PQ",
        "Light RMSE",
        "Light MAE",
        "mIoU",
        "uECE",
    ]
    rows = []
    for key in ("latest", "log_odds_softmax", "evidential"):
        m = metrics["mapping"][key]
        rows.append(
            [
                METHOD_LABELS[key],
                _f(m["iou"]["drivable"]),
                _f(m["iou"]["marking"]),
                _f(m["iou"]["sign"]),
                _f(m["pq"]["sign"]),
                _f(m["center_rmse_m"]["sign"], 2),
                _f(m["center_mae_m"]["sign"], 2),
                _f(m["iou"]["light"]),
                _f(m["pq"]["light"]),
                _f(m["center_rmse_m"]["light"], 2),
                _f(m["center_mae_m"]["light"], 2),
                _f(m["miou"]),
                _f(m["uece"]),
            ]
        )
    return head, rows


def _pm(entry: dict[str, Any], key: str) -> str:
    mae, std = entry["mae"][key], entry["mae_std"][key]
    if len(entry["seeds"]) > 1:
        return f"{_f(mae, 2)} ± {_f(std, 2)}"
    return _f(mae, 2)


def ablation_table(metrics: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table IV: MAE (± std over seeds) and RMSE of trans / lat / long / yaw."""
    keys = ("trans", "lat", "long", "yaw_deg")
    head = ["Importance weight"]
    head += [f"MAE {k}" for k in ("trans", "lat", "long", "yaw")]
    head += [f"RMSE {k}" for k in ("trans", "lat", "long", "yaw")]
    rows = []
    for key, label in ABLATION_TABLE:
        e = metrics["localization"][key]
        rows.append([label] + [_pm(e, k) for k in keys] + [_f(e["rmse"][k], 2) for k in keys])
    return head, rows


def _two_column(
    metrics: dict[str, Any], table: Sequence[tuple[str, str]], first: str
) -> tuple[list[str], list[list[str]]]:
    head = [first, "MAE trans", "MAE yaw", "RMSE trans", "RMSE yaw"]
    rows = []
    for key, label in table:
        e = metrics["localization"][key]
        rows.append(
            [
                label,
                _pm(e, "trans"),
                _pm(e, "yaw_deg"),
                _f(e["rmse"]["trans"], 2),
                _f(e["rmse"]["yaw_deg"], 2),
            ]
        )
    return head, rows


def weight_table(metrics: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table V: the weight metrics, plain."""
    return _two_column(metrics, WEIGHT_TABLE, "Weight metric")


def regularizer_table(metrics: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table VI: the full method over r."""
    return _two_column(metrics, REGULARIZER_TABLE, "Regularizer")


TABLES = (
    ("Table II: perception (pixels of the mapping drive) [%]", "perception"),
    ("Table III: mapping vs ground truth (IoU, PQ, uECE in %; RMSE, MAE in m)", "mapping"),
    ("Table IV: localization ablation (m; yaw in deg; MAE ± std over seeds)", "ablation"),
    ("Table V: weight metric ablation (m; yaw in deg)", "weight"),
    ("Table VI: regularizer ablation, full method (m; yaw in deg)", "regularizer"),
)


def all_tables(
    metrics: dict[str, Any], details: dict[str, Any]
) -> list[tuple[str, list[str], list[list[str]]]]:
    makers = {
        "perception": lambda: perception_table(details),
        "mapping": lambda: mapping_table(metrics),
        "ablation": lambda: ablation_table(metrics),
        "weight": lambda: weight_table(metrics),
        "regularizer": lambda: regularizer_table(metrics),
    }
    return [(title, *makers[kind]()) for title, kind in TABLES]


def _markdown_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(" --- " for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# figures


def write_figures(result: DemoResult, out: Path) -> dict[str, Path]:
    """Fig. 5, 1, 4, 6 as PNG files in ``out``."""
    cfg = result.config
    taxonomy = cfg.taxonomy()
    pm = result.map
    layers = pm.layers("evidential", probabilities=False)
    panels = MapPanels.from_layers(
        layers.window,
        layers.classes,
        layers.uncertainty,
        layers.counts,
        result.mapping_drive.gt_map,
    )
    mapping_xy = result.mapping_drive.gt_poses[:, :2, 3]
    center = mapping_xy[len(mapping_xy) // 2]
    paths: dict[str, Path] = {}
    paths["fig5"] = plot_map_panels(
        [("whole map", panels), ("30 m crop", panels.crop(center, 30.0))],
        taxonomy,
        out / FIGURES["fig5"],
        title=f"Evidential map, seed {cfg.simulation.seed}",
    )
    full = result.runs["full"][0]
    gt_xy = result.localization_poses[:, :2, 3]
    paths["fig1"] = plot_trajectory_on_map(
        panels,
        taxonomy,
        gt_xy,
        full.estimates[:, :2],
        [result.particle_snapshots[k][:, :2] for k in sorted(result.particle_snapshots)],
        out / FIGURES["fig1"],
        title=f"Full method, localization seed {full.seed}: trajectory and particle clouds",
    )
    paths["fig4"] = plot_error_over_time(
        {
            "mIoU baseline": [r.errors for r in result.runs["miou"] if r.errors is not None],
            "full method": [r.errors for r in result.runs["full"] if r.errors is not None],
        },
        full.timestamps,
        out / FIGURES["fig4"],
        title="Localization error over time",
    )
    paths["fig6"] = plot_calibration_curves(
        {METHOD_LABELS[k]: result.mapping[k].calibration for k in METHODS},
        out / FIGURES["fig6"],
        title=f"Calibration of the map ({cfg.evaluation.uece_bins} bins of u~)",
    )
    return paths


# ------------------------------------------------------------------------------------------
# report.md


def _shared_note(result: DemoResult) -> str:
    pairs = [(k, v) for k, v in result.shared.items() if k != v]
    if not pairs:
        return "Every variant has its own configuration and its own runs."
    text = ", ".join(f"`{k}` = `{v}`" for k, v in pairs)
    return (
        f"Variants with identical configurations share one run: {text} (the same filter, "
        "seeds and numbers, computed once and reported under both keys)."
    )


def _subsets_note(details: dict[str, Any]) -> str:
    """One sentence under Table III: mIoU over the cells seen twice or more / with u~ < 0.5."""
    parts = []
    labels = (
        ("evidential", "evidential"),
        ("log_odds_softmax", "log-odds-softmax"),
        ("latest", "latest"),
    )
    for key, label in labels:
        subs = details.get("mapping_cell_subsets", {}).get(key, {})
        if not subs:
            continue
        text = " and ".join(
            f"{_f(v['miou'])} % ({_f(100 * v['share'])} % of the cells)" for v in subs.values()
        )
        parts.append(f"{label} {text}")
    if not parts:
        return ""
    return (
        "Diagnostic (not a table of the paper): mIoU of the same maps over the cells measured "
        "at least twice and over those with u~ < 0.5: " + "; ".join(parts) + "."
    )


def render_report(
    result: DemoResult,
    metrics: dict[str, Any],
    details: dict[str, Any],
    *,
    quick: bool,
    command: str,
) -> str:
    cfg = result.config
    c = result.counts
    seeds = ", ".join(str(s) for s in cfg.evaluation.seeds)
    lines = [
        "# uplam demo report",
        "",
        f"Command: `{command}`"
        + (" (quick mode: reduced drive, particles and seeds)" if quick else ""),
        "",
        f"- Town and route: `simulation.seed = {cfg.simulation.seed}`; mapping drive "
        f"{c['mapping_frames']} frames; localization drive (second pass, sensor seed "
        f"{details['localization_drive']['sensor_seed']}, poses "
        f"{details['localization_drive']['time_offset_s']:.3f} s later) "
        f"{c['localization_frames']} frames.",
        f"- Map: {c['map_cells']} observed cells at {cfg.mapping.resolution_m} m; localization "
        f"in the evidential map with {c['particles']} particles, seeds {seeds}; odometry "
        f"simulated with sigma = {cfg.odometry.relative_sigma} |v| per seed.",
        f"- Mapping metrics over cells observed in the map and known in the ground truth; "
        f"uECE with {cfg.evaluation.uece_bins} equal-width bins of u~; localization errors "
        "over all frames of each run, mean over seeds (± sample std of the MAE). "
        "docs/evaluation.md describes the protocol.",
        f"- {_shared_note(result)}",
        "",
    ]
    figs = {
        "perception": None,
        "mapping": ("fig5", "Fig. 5: ground truth, predicted map, uncertainty, error"),
        "ablation": ("fig4", "Fig. 4: localization error over time"),
    }
    for (title, head, rows), (_, kind) in zip(all_tables(metrics, details), TABLES, strict=True):
        lines += [f"## {title}", "", _markdown_table(head, rows), ""]
        if kind == "mapping":
            lines += [_subsets_note(details), ""]
        fig = figs.get(kind)
        if fig is not None:
            lines += [f"![{fig[1]}]({FIGURES[fig[0]]})", ""]
    lines += [
        "## Figures",
        "",
        f"![Fig. 1: map, trajectory and particle clouds]({FIGURES['fig1']})",
        "",
        f"![Fig. 6: calibration curves]({FIGURES['fig6']})",
        "",
        "## Run",
        "",
        "| stage | seconds |",
        "| --- | --- |",
    ]
    lines += [f"| {k.removesuffix('_s')} | {v:.1f} |" for k, v in result.timings.items()]
    lines += [
        "",
        f"Particle clouds of Fig. 1: the `full` run of seed {cfg.evaluation.seeds[0]} replayed; "
        f"largest deviation of the replayed estimates from the run's: "
        f"{result.replay_max_deviation:.2e}.",
        "",
        "Files: `metrics.json` (the schema of docs/evaluation.md), `details.json` (pixel "
        "metrics, instance counts, per-seed errors, timings), `config.yaml` (the resolved "
        "configuration: `uplam demo --config config.yaml` repeats this run).",
        "",
    ]
    return "\n".join(lines)


def write_outputs(
    result: DemoResult, out: Path, *, quick: bool, command: str
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Write every file of a run folder; returns (metrics, details)."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = build_metrics(result)
    details = build_details(result)
    result.config.save_yaml(out / "config.yaml")
    write_figures(result, out)
    atomic_write_text(out / "details.json", json.dumps(details, indent=2) + "\n")
    # the summaries last: a run that stops part-way leaves none beside other figures
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    atomic_write_text(
        out / "report.md", render_report(result, metrics, details, quick=quick, command=command)
    )
    return metrics, details


def print_tables(metrics: dict[str, Any], details: dict[str, Any]) -> None:
    """The tables of report.md on the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    # Table III has 13 columns: wider than 80 characters, narrower than most terminals
    console.width = max(console.width, 150)
    for title, head, rows in all_tables(metrics, details):
        table = Table(title=title, title_justify="left")
        for i, h in enumerate(head):
            table.add_column(h, justify="left" if i == 0 else "right")
        for r in rows:
            table.add_row(*r)
        console.print(table)
