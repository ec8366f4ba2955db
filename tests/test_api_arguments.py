"""The typed Python API refuses what it would misread, naming the argument: counts and class
counts that are not integers, negative seeds, non-callable sources, short poses, and frame
indices that are not integers (as a list does); the top-level names resolve, and one that needs
a missing extra says which."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import uplam
from simulation_support import small_config
from uplam import UplamConfig
from uplam.geometry import GridWindow, cell_indices, transform_points_se2
from uplam.localization import GlobalMap, Localizer, ParticleFilter, simulate_odometry
from uplam.simulation import SyntheticDrive


def _map(num_classes: object = 4) -> GlobalMap:
    classes = np.zeros((10, 10), np.uint8)
    return GlobalMap(
        GridWindow(0, 0, 10, 10, 0.2), classes, np.zeros((10, 10), np.int32), num_classes
    )  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [2.7, True, "4"])
def test_global_map_class_count_must_be_an_integer(bad):
    with pytest.raises(ValueError, match="num_classes: expected an integer"):
        _map(bad)
    assert _map(np.int64(4)).num_classes == 4


@pytest.mark.parametrize("bad", ["5", 2.5, True])
def test_particle_count_must_be_an_integer(bad):
    pf = ParticleFilter(_map())
    with pytest.raises(ValueError, match="num_particles: expected an integer"):
        pf.initialize_gaussian((1.0, 1.0, 0.0), num_particles=bad)
    pf.initialize_gaussian((1.0, 1.0, 0.0), num_particles=5.0)
    assert pf.num_particles == 5


def test_seeds_must_be_non_negative_integers():
    with pytest.raises(ValueError, match="rng: must be >= 0"):
        ParticleFilter(_map(), rng=-1)
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    with pytest.raises(ValueError, match="seed: must be >= 0"):
        simulate_odometry(poses, seed=-1)
    with pytest.raises(ValueError, match="seed: expected an integer"):
        simulate_odometry(poses, seed=1.5)  # type: ignore[arg-type]
    same = simulate_odometry(poses, seed=np.random.default_rng(3)).velocities
    assert np.array_equal(same, simulate_odometry(poses, seed=3).velocities)


def test_localizer_sources_must_be_callable():
    with pytest.raises(ValueError, match="local_maps: expected a callable"):
        Localizer(_map(), UplamConfig(), local_maps=[])  # type: ignore[arg-type]


def test_geometry_arguments_are_named():
    with pytest.raises(ValueError, match=r"pose: expected \(x, y, yaw\)"):
        transform_points_se2(np.zeros((1, 2)), (0.0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"points: coordinate 1e300 m has no cell") as info:
        cell_indices(np.array([[1e300, 0.0]]), 0.1)
    assert len(str(info.value)) < 150
    with pytest.raises(ValueError, match="coordinate NaN m"):
        cell_indices(np.array([[0.0, np.nan]]), 0.1)


def test_frame_indices_are_integers_as_for_a_list():
    drive = SyntheticDrive(small_config(seed=3, frames=2))
    with pytest.raises(TypeError):
        drive[1.0]  # type: ignore[index]
    with pytest.raises(IndexError, match="frame index 2 out of range for a drive of 2 frames"):
        drive[2]
    assert drive[np.int64(-1)].index == drive[1].index == 1


def test_every_public_name_resolves():
    import importlib.util

    missing = {m for m in ("torch", "zarr", "distributed") if importlib.util.find_spec(m) is None}
    for name in uplam.__all__:
        try:
            value = getattr(uplam, name)
        except ModuleNotFoundError as exc:
            # a name of an extra that is not installed says which extra (tested below)
            if missing and "needs the" in str(exc) and "extra" in str(exc):
                continue
            raise
        assert value is not None, name


def test_a_name_of_a_missing_extra_says_which_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # as if torch were not installed
    for module in [m for m in sys.modules if m.startswith("uplam.perception")]:
        monkeypatch.delitem(sys.modules, module)
    for attribute in ("EvidentialSegmenter", "perception"):  # re-imported below, restored after
        monkeypatch.delitem(vars(uplam), attribute, raising=False)
    with pytest.raises(ModuleNotFoundError, match=r"needs the torch extra .*'uplam\[torch\]'"):
        _ = uplam.EvidentialSegmenter


def test_text_arrays_are_not_taken_for_numbers():
    from uplam._validation import as_array

    # numpy would cast '0' to True and '7' to 7
    with pytest.raises(ValueError, match="valid: expected numbers"):
        as_array(np.array([["1", "0"], ["0", "1"]]), "valid", (2, 2), np.bool_)
    with pytest.raises(ValueError, match="instance: expected numbers"):
        as_array(np.array([b"7", b"2"]), "instance", (2,), np.int32)
    with pytest.raises(ValueError, match="xy: expected numbers"):
        as_array(np.array([1.0, "2"], dtype=object), "xy", (2,), np.float64)
    assert as_array(np.array([1, 2.5], dtype=object), "xy", (2,), np.float64).tolist() == [1, 2.5]


def test_text_numbers_are_plain_finite_decimals(tmp_path):
    from uplam._validation import decimal_numbers
    from uplam.localization.trajectory import read_tum

    assert decimal_numbers(["1", "-2.5", ".5", "3e-2"]) == [1.0, -2.5, 0.5, 0.03]
    for bad in ("nan", "inf", "1_0", "\uff11", "1e999", "0x10", "one"):
        with pytest.raises(ValueError, match="not a finite decimal number"):
            decimal_numbers(["1", bad])
    tum = tmp_path / "t.tum"
    tum.write_text("0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"t.tum:2: not a finite decimal number: 'nan'"):
        read_tum(tum)
