"""The benchmark scripts still run: each one on a tiny workload, its parity checks included.

Speed is not checked here (benches/README.md); a script that no longer matches the package's
API, or whose Rust and NumPy contenders stopped agreeing, fails.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHES = Path(__file__).resolve().parents[1] / "benches"


def _requires(*modules: str) -> list[pytest.MarkDecorator]:
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    return [pytest.mark.skipif(bool(missing), reason=f"needs {', '.join(missing)}")]


CASES = [
    pytest.param(
        "bench_mapping.py",
        ["--frames", "3", "--points", "2000", "--repeats", "1"],
        {"points_per_s_rust", "points_per_s_numpy", "ratio", "bytes_per_cell"},
        id="mapping",
    ),
    pytest.param(
        "bench_mapping.py",
        ["--frames", "3", "--points", "2000", "--repeats", "1", "--order", "shuffled"],
        {"points_per_s_rust", "points_per_s_numpy", "ratio", "bytes_per_cell"},
        id="mapping-shuffled",
    ),
    pytest.param(
        "bench_geometry.py",
        ["--points", "1000", "--repeats", "1"],
        {"cell_indices_ratio", "projection_ratio", "transform_se2_ratio"},
        id="geometry",
    ),
    pytest.param(
        "bench_localization.py",
        ["--particles", "20", "--cells", "500", "--repeats", "1", "--quick"],
        {"cell_matches_per_s_rust", "cell_matches_per_s_numpy", "ratio", "max_abs_log_weight_diff"},
        id="localization",
    ),
    pytest.param(
        "bench_sparse_map.py",
        ["--length-m", "100", "--frames", "3", "--particles", "10", "--store"],
        {"sparse_map_bytes", "dense_map_bytes", "store_step_ms_mean", "identical"},
        id="sparse-map",
        marks=_requires("zarr"),
    ),
    pytest.param(
        "bench_simulation.py",
        ["--frames", "2"],
        {"frames_per_s", "rays_per_s_rust", "rays_per_s_numpy", "ray_agreement"},
        id="simulation",
    ),
    pytest.param(
        "bench_distributed.py",
        ["--drives", "2", "--frames", "4", "--points", "500", "--chunk", "2", "--repeats", "1"],
        {"landmarks_identical", "merge_ratio_numpy_over_rust", "store_bytes_per_cell"},
        id="distributed",
        marks=_requires("dask", "distributed", "zarr"),
    ),
    pytest.param(
        "bench_perception_network.py",
        ["--height", "32", "--width", "64", "--batch", "1", "--repeats", "1"],
        {"parameters", "train_step_s", "infer_images_per_s"},
        id="perception-network",
        marks=_requires("torch"),
    ),
]


@pytest.mark.parametrize(("script", "args", "keys"), CASES)
def test_bench_runs_and_ends_with_its_json(tmp_path, script, args, keys):
    proc = subprocess.run(
        [sys.executable, str(BENCHES / script), *args, "--json"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "parity check failed" not in proc.stdout + proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert isinstance(result, dict)
    assert keys <= result.keys(), sorted(keys - result.keys())
    # the scripts' own agreement flags, where they report one
    for flag in ("identical", "counts_match_numpy"):
        assert result.get(flag, True) is True, flag
    if "ray_agreement" in result:
        assert result["ray_agreement"] == 1.0
