"""``uplam localize``: particle-filter localization of a drive in a panoptic map."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import typer

from uplam.cli.filter_notes import FilterNotes
from uplam.cli.options import (
    ConfigFileOption,
    DeviceOption,
    OverridesOption,
    check_device_name,
    error_text,
    refused,
)
from uplam.config import ConfigError, load_config

if TYPE_CHECKING:
    from uplam.config import UplamConfig
    from uplam.data.dataset import Dataset
    from uplam.localization import GlobalMap, WindowedGlobalMap

GROUND_TRUTH_MAP = "ground-truth"
MAP_FILE = "map.npz"
"""The map file in a folder written by ``uplam map``."""
STORE_DIR = "map.zarr"
"""The tile store in a folder written by ``uplam map`` with a scheduler (maps of any size)."""


def localize(
    dataset: Annotated[Path, typer.Argument(help="The drive to localize (a dataset folder).")],
    map_dir: Annotated[
        str,
        typer.Option(
            "--map",
            help=f"Map folder written by 'uplam map' (its map.npz, else its map.zarr tile store), "
            f"a map.npz, a tile store, or '{GROUND_TRUTH_MAP}' for the dataset's own "
            "ground-truth BEV map.",
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output folder (default: results/<timestamp>/)."),
    ] = None,
    particles: Annotated[
        int | None,
        typer.Option("--particles", "-n", help="Particles (localization.num_particles)."),
    ] = None,
    seeds: Annotated[
        int | None,
        typer.Option(
            "--seeds",
            "-s",
            min=1,
            help="Runs with seeds 0 .. S-1 (sets evaluation.seeds; default: its 0, 1, 2).",
        ),
    ] = None,
    config: ConfigFileOption = None,
    overrides: OverridesOption = None,
    dataloader: Annotated[
        str | None, typer.Option("--dataloader", help="Dataloader name (default: guessed).")
    ] = None,
    perception: Annotated[
        str, typer.Option("--perception", help="Perception spec for the local maps.")
    ] = "precomputed",
    device: DeviceOption = "cpu",
    method: Annotated[
        str | None,
        typer.Option("--method", help="Map aggregation for both maps (mapping.method)."),
    ] = None,
    odometry: Annotated[
        str,
        typer.Option(
            "--odometry",
            help="'simulated' (SPEC 5: reference motion plus 0.25 |v| noise, per seed) or a "
            "pose source (e.g. file:PATH, kiss-icp) whose motion is used as it is.",
        ),
    ] = "simulated",
    reference_spec: Annotated[
        str,
        typer.Option(
            "--poses",
            help="Reference poses (odometry source and error reference): 'dataset' or a pose "
            "source such as file:PATH (e.g. the poses_kiss_icp.npy of a map run) or kiss-icp.",
        ),
    ] = "dataset",
    ablation: Annotated[
        str | None,
        typer.Option("--ablation", help="Weight variant: miou, miou+reg, miou+reg+unc, full, ..."),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Localize every frame of DATASET in a map with the particle filter.

    Writes per run folder, per seed, the trajectory (TUM, KITTI, .npy) and the per-frame
    errors (CSV); metrics.json, config.yaml, an error plot (errors.png) and the map with the
    trajectories (trajectory.png)."""
    from uplam.cli.interrupts import abandon_unfinished
    from uplam.data.dataset import check_taxonomy
    from uplam.data.registry import DataloaderRegistry
    from uplam.io.results import OutputFolderError, RunFolder, RunStart, check_output_dir
    from uplam.localization import Localizer
    from uplam.localization.ablations import ablation_config

    started = RunStart()  # for run.json: the folder is opened once the runs are done

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(config, overrides or [])
        extra = [f"mapping.method={method}"] if method is not None else []
        if particles is not None:
            extra.append(f"localization.num_particles={particles}")
        if seeds is not None:
            extra.append(f"evaluation.seeds={list(range(seeds))}")
        if extra:
            cfg = cfg.with_overrides(extra)
        if ablation is not None:
            cfg = cfg.model_copy(
                update={"localization": ablation_config(ablation, cfg.localization)}
            )
    except (ConfigError, ValueError) as exc:
        raise refused(exc) from None
    if out is not None:
        try:
            check_output_dir(out)  # before the runs, so that a bad --out costs nothing
        except OutputFolderError as exc:
            raise refused(exc) from None
        if (out / MAP_FILE).exists() or (out / STORE_DIR).exists():
            # its config.yaml and metrics.json are the map's: localization would replace them
            raise refused(
                ValueError(f"--out: {out} holds a map ({MAP_FILE} / {STORE_DIR}); choose another")
            )

    try:
        check_device_name(device)
        ds = DataloaderRegistry.default().open(dataset, dataloader)
        check_taxonomy(ds, cfg.taxonomy(), str(dataset))
        global_map = _load_global_map(map_dir, ds, cfg)
        from uplam.perception.providers import resolve_perception

        # 'precomputed' too: its provider says which frame or camera lacks perception
        per = resolve_perception(perception, device)
        from uplam.data.pose_sources import resolve_poses

        reference = (
            None
            if reference_spec == "dataset"
            else resolve_poses(reference_spec, ds, None, progress=progress)
        )
        increments = None
        if odometry != "simulated":
            from uplam.localization import planar_increments

            increments = planar_increments(resolve_poses(odometry, ds, None, progress=progress))
        localizer = Localizer(global_map, cfg, perception=per)
    except (FileNotFoundError, KeyError, ValueError, ImportError) as exc:
        raise refused(exc) from None
    warnings = _plausibility_warnings(ds, reference, str(dataset), cfg)
    try:
        with FilterNotes() as notes:
            runs = localizer.run(
                ds,
                seeds=cfg.evaluation.seeds,
                odometry=increments,
                reference_poses=reference,
                progress=progress,
            )
    except (FileNotFoundError, KeyError, ValueError, ImportError) as exc:
        typer.echo(f"error: {error_text(exc)}", err=True)
        raise typer.Exit(code=1) from None
    for text in notes.lines(len(cfg.evaluation.seeds)):
        typer.echo(f"warning: {dataset}: {text}", err=True)
        warnings.append(f"{dataset}: {text}")

    try:
        folder = RunFolder.open(out, cfg.run.results_dir, started)
    except OutputFolderError as exc:
        raise refused(exc) from None
    with abandon_unfinished(folder):
        folder.begin_writing("metrics.json")
        _write_outputs(
            folder.path,
            runs,
            cfg,
            dataset,
            map_dir,
            global_map,
            odometry,
            reference_spec,
            warnings,
        )
        folder.complete()
    typer.echo(f"wrote {folder.path}")


def _write_outputs(
    run_dir: Path,
    runs: list[Any],
    cfg: Any,
    dataset: Path,
    map_dir: str,
    global_map: Any,
    odometry: str,
    reference_spec: str,
    warnings: list[str],
) -> None:
    """The run folder's files (metrics.json last, with the plausibility ``warnings``) and the
    metrics table."""
    from uplam.io.atomic import atomic_write_text
    from uplam.localization import aggregate_over_seeds
    from uplam.localization.plots import plot_errors, plot_trajectories_on_map
    from uplam.localization.trajectory import write_kitti, write_npy, write_tum

    cfg.save_yaml(run_dir / "config.yaml")
    _remove_stale_seed_files(run_dir, [r.seed for r in runs])
    per_seed = {}
    for run in runs:
        stem = f"seed{run.seed}"
        poses = run.poses()
        write_tum(run_dir / f"trajectory_{stem}.tum", run.timestamps, poses)
        write_kitti(run_dir / f"trajectory_{stem}.kitti", poses)
        write_npy(run_dir / f"trajectory_{stem}.npy", poses)
        entry: dict[str, object] = {
            "stats": run.stats.to_dict(),
            "step_ms_mean": float(np.mean(run.step_ms)),
            "step_ms_p95": float(np.percentile(run.step_ms, 95)),
            "particles_final": int(run.particle_counts[-1]),
        }
        if run.errors is not None and run.summary is not None:
            run.errors.to_csv(run_dir / f"errors_{stem}.csv", run.timestamps)
            entry["errors"] = run.summary.to_dict()
        per_seed[str(run.seed)] = entry
    metrics: dict[str, object] = {
        "dataset": str(dataset),
        "map": map_dir,
        "map_source": _map_source(global_map),
        "odometry": odometry,
        "reference_poses": reference_spec,
        "frames": len(runs[0].timestamps),
        "seeds": [r.seed for r in runs],
        "units": {"distances": "m", "yaw": "deg"},
        "per_seed": per_seed,
        "warnings": warnings,
    }
    summaries = [r.summary for r in runs if r.summary is not None]
    if summaries:
        metrics["over_seeds"] = aggregate_over_seeds(summaries).to_dict()
        plot_errors(runs, run_dir / "errors.png", title=f"{dataset.name}: localization errors")
    plot_trajectories_on_map(
        runs,
        global_map,
        cfg.taxonomy(),
        run_dir / "trajectory.png",
        title=f"{dataset.name} in {map_dir}",
    )
    atomic_write_text(run_dir / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    if summaries:
        _print_metrics_table(metrics)
        mean = metrics["over_seeds"]["mean"]["mae"]  # type: ignore[index]
        typer.echo(
            "MAE over seeds: "
            + ", ".join(f"{k} {v:.3f}{' deg' if k == 'yaw' else ' m'}" for k, v in mean.items())
        )


_TABLE_ERRORS = (
    ("mae", "translational", "MAE trans"),
    ("mae", "lateral", "MAE lat"),
    ("mae", "longitudinal", "MAE long"),
    ("mae", "yaw", "MAE yaw"),
    ("rmse", "translational", "RMSE trans"),
    ("rmse", "yaw", "RMSE yaw"),
)


def _plausibility_warnings(
    ds: Dataset, reference: np.ndarray | None, label: str, cfg: UplamConfig
) -> list[str]:
    """The plausibility findings of the drive (its ``reference`` poses world <- vehicle, None:
    its own) and of the localization section, each printed once on stderr (``warning: LABEL:
    message``; a configuration finding names its field instead); the lines for metrics.json."""
    from uplam.cli.map_cmd import drive_warnings
    from uplam.data.plausibility import check_localization_config

    lines = drive_warnings(ds, reference, label)
    for finding in check_localization_config(cfg.localization):
        typer.echo(f"warning: {finding.message}", err=True)
        lines.append(finding.message)
    return lines


def _print_metrics_table(metrics: dict[str, Any]) -> None:
    """Per-seed errors and their mean +- std over seeds, as a rich table on stdout."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Localization errors (m; yaw in deg)", title_justify="left")
    table.add_column("seed", no_wrap=True)
    for _, _, head in _TABLE_ERRORS:
        table.add_column(head, justify="right", no_wrap=True)
    table.add_column("ms/frame", justify="right", no_wrap=True)
    for seed, entry in metrics["per_seed"].items():
        errors = entry.get("errors")
        if errors is None:
            continue
        cells = [f"{errors[kind][axis]:.3f}" for kind, axis, _ in _TABLE_ERRORS]
        table.add_row(seed, *cells, f"{entry['step_ms_mean']:.1f}")
    over = metrics["over_seeds"]
    table.add_row(
        "mean ± std",
        *(
            f"{over['mean'][kind][axis]:.3f} ± {over['std'][kind][axis]:.3f}"
            for kind, axis, _ in _TABLE_ERRORS
        ),
        "",
    )
    console = Console()
    # 8 columns with "mean ± std" cells: wider than 80 characters, narrower than most terminals
    console.width = max(console.width, 132)
    console.print(table)


def _load_global_map(
    map_dir: str, dataset: Dataset, cfg: UplamConfig
) -> GlobalMap | WindowedGlobalMap:
    """The map ``--map`` names, checked against the configuration (classes, resolution, what
    a windowed map cannot do) before any frame is read."""
    from uplam.localization.localizer import check_random_poses

    global_map = _open_global_map(map_dir, dataset, cfg)
    resolution = cfg.mapping.resolution_m
    if not np.isclose(global_map.resolution, resolution, rtol=1e-9, atol=0.0):
        raise ValueError(
            f"map {map_dir}: cells of {global_map.resolution} m, the configuration's local maps "
            f"{resolution} m; use the map's configuration (--config MAPDIR/config.yaml) or "
            f"--set mapping.resolution_m={global_map.resolution}"
        )
    check_random_poses(global_map, cfg.localization)
    return global_map


def _map_source(global_map: GlobalMap | WindowedGlobalMap) -> str:
    """What metrics.json says was read: the tile store's path, or the kind of map."""
    from uplam.localization import GlobalMap

    store = getattr(global_map, "store", None)
    if store is not None:
        return f"tile store {store.path}"
    return "ground-truth map" if isinstance(global_map, GlobalMap) else MAP_FILE


def _remove_stale_seed_files(run_dir: Path, seeds: list[int]) -> None:
    """Per-seed files an earlier run left in ``run_dir`` for seeds this run did not run: they
    would sit beside a metrics.json that does not list them."""
    keep = {f"seed{s}" for s in seeds}
    for pattern in (
        "trajectory_seed*.tum",
        "trajectory_seed*.kitti",
        "trajectory_seed*.npy",
        "errors_seed*.csv",
    ):
        for path in run_dir.glob(pattern):
            if path.is_file() and path.stem.split("_")[-1] not in keep:
                path.unlink()


def _open_global_map(
    map_dir: str, dataset: Dataset, cfg: UplamConfig
) -> GlobalMap | WindowedGlobalMap:
    from uplam.data.dataset import check_taxonomy, gt_map
    from uplam.localization import GlobalMap, SparseGlobalMap, TileStoreGlobalMap

    if map_dir == GROUND_TRUTH_MAP:
        gt = gt_map(dataset)
        if gt is None:
            raise ValueError("the dataset has no ground-truth map; pass --map MAPDIR")
        return GlobalMap.from_ground_truth(gt, cfg.taxonomy().num_classes)
    from uplam.io.results import follow_latest

    # results/latest: a link, or on file systems without links a text file naming the run
    path = follow_latest(map_dir)
    if path.is_dir() and not (path / MAP_FILE).exists():
        store = path / STORE_DIR if (path / STORE_DIR).is_dir() else path
        if (store / "zarr.json").exists():
            # read window by window: a fleet map may be larger than this machine's memory
            store_map = TileStoreGlobalMap(store, cfg.mapping.method)
            check_taxonomy(store_map, cfg.taxonomy(), f"tile store {store}")
            return store_map
        raise FileNotFoundError(
            f"{path}: holds neither {MAP_FILE} nor a tile store ({STORE_DIR}); run 'uplam map' "
            "first"
        )
    if path.is_dir():
        path = path / MAP_FILE
    if not path.exists():
        raise FileNotFoundError(f"map does not exist: {path} (run 'uplam map' first)")
    from uplam.mapping import PanopticMap

    panoptic_map = PanopticMap.load(path)
    check_taxonomy(panoptic_map, cfg.taxonomy(), f"map {path}")
    if panoptic_map.num_cells == 0:
        raise ValueError(f"map {path}: has no observed cells; there is nothing to localize in")
    # Sparse: the particles are scored in windows around them, so memory follows the map's
    # cells and not its bounding box (a long drive's box is many times its cells).
    return SparseGlobalMap.from_panoptic_map(panoptic_map, cfg.mapping.method)
