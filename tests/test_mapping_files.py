"""Map files (round trip, truncation, corruption, versions) and image / ROS exports."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from mapping_helpers import sign_scene
from uplam import VOID_ID
from uplam.data import Frame
from uplam.geometry import GridWindow, se3_from_se2
from uplam.mapping import MapBuilder, MapFormatError, PanopticMap
from uplam.mapping.export import (
    ROS_FREE,
    ROS_OCCUPIED,
    ROS_UNKNOWN,
    export_ros_map,
    panoptic_image,
    ros_occupancy,
    save_png,
    uncertainty_image,
)
from uplam.mapping.map_file import HEADER_NAME, read_header

METHODS = ("evidential", "log-odds-softmax", "latest")


@pytest.fixture(scope="module")
def sign_map() -> PanopticMap:
    rng = np.random.default_rng(0)
    b = MapBuilder()
    for i in range(3):
        calib, per, pts = sign_scene(rng)
        b.integrate(
            Frame(i, 0.1 * i, pts, calib, perception={"front": per}),
            None,
            se3_from_se2(0.2 * i, 0.1, 0.05),
        )
    return b.map


def test_round_trip_is_exact(sign_map, tmp_path):
    path = sign_map.save(tmp_path / "m.npz")
    back = PanopticMap.load(path)
    assert back.raw_cells().equals(sign_map.raw_cells())
    assert back.taxonomy == sign_map.taxonomy
    assert (back.resolution, back.tile_size) == (sign_map.resolution, sign_map.tile_size)
    np.testing.assert_array_equal(back.landmarks.ids, sign_map.landmarks.ids)
    np.testing.assert_array_equal(back.landmarks.centers, sign_map.landmarks.centers)
    for method in METHODS:
        np.testing.assert_array_equal(
            back.layers(method).probabilities, sign_map.layers(method).probabilities
        )
    # a standard container: numpy reads every array without pickle, the header is JSON
    with np.load(path, allow_pickle=False) as npz:
        assert npz["cells/counts"].sum() == sign_map.cells().counts.sum()
    header = read_header(path)
    assert header["format"] == "uplam-panoptic-map" and header["version"] == 2
    assert header["quantization"]["evidence_frac_bits"] == 20
    assert header["quantization"]["log_odds_frac_bits"] == 24


def test_cells_are_grouped_by_tile(sign_map, tmp_path):
    path = sign_map.save(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as npz:
        coords, offsets = npz["tiles/coords"], npz["tiles/offsets"]
        ix, iy = npz["cells/ix"], npz["cells/iy"]
    t = sign_map.tile_size
    assert coords.shape[0] == sign_map.num_tiles and offsets[-1] == sign_map.num_cells
    for j in range(coords.shape[0]):
        block = slice(offsets[j], offsets[j + 1])
        assert np.all(ix[block] // t == coords[j, 0]) and np.all(iy[block] // t == coords[j, 1])


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(fraction=st.floats(0.0, 0.999))
def test_truncated_file_raises(sign_map, tmp_path, fraction):
    # that a failed save keeps the old file: test_interrupted_write_keeps_the_old_file
    path = tmp_path / "map.npz"
    sign_map.save(path)
    good = path.read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(good[: int(len(good) * fraction)])
    with pytest.raises(MapFormatError, match=r"truncated|corrupt|not a"):
        PanopticMap.load(bad)
    assert path.read_bytes() == good


def test_interrupted_write_keeps_the_old_file(sign_map, tmp_path, monkeypatch):
    path = tmp_path / "map.npz"
    sign_map.save(path)
    good = path.read_bytes()

    def fail(*args, **kwargs):
        raise OSError("no space left on device")

    monkeypatch.setattr(np.lib.format, "write_array", fail)
    with pytest.raises(OSError, match="no space"):
        sign_map.save(path)
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["map.npz"]


def _rewrite(src, dst, header=None, drop=None, replace=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if info.filename == drop:
                continue
            data = zin.read(info.filename)
            if info.filename == HEADER_NAME and header is not None:
                data = json.dumps(header).encode()
            if replace and info.filename in replace:
                data = replace[info.filename]
            zout.writestr(info.filename, data)


def test_bad_headers_and_arrays_raise_clear_errors(sign_map, tmp_path):
    path = sign_map.save(tmp_path / "m.npz")
    header = read_header(path)
    cases = {
        "newer": ({**header, "version": 3}, None, None, "newer uplam"),
        "version 1": ({**header, "version": 1}, None, None, r"format version 1 .* rebuild"),
        "other format": ({**header, "format": "x"}, None, None, "not a uplam-panoptic-map"),
        "no header": (None, HEADER_NAME, None, "no header.json"),
        "missing array": (None, "cells/counts.npy", None, "cells/counts is missing"),
        "shape": ({**header, "num_cells": header["num_cells"] + 1}, None, None, "shape"),
        "quantization": (
            {**header, "quantization": {**header["quantization"], "evidence_frac_bits": 16}},
            None,
            None,
            "quantization",
        ),
        "json": (None, None, {HEADER_NAME: b"{not json"}, "not valid JSON"),
        "bool version": ({**header, "version": True}, None, None, "invalid format version"),
        "tile size 0": ({**header, "tile_size_cells": 0}, None, None, "tile_size_cells"),
        "landmarks": ({**header, "landmarks": 5}, None, None, "track_radius_m"),
        "radius": ({**header, "landmarks": {"track_radius_m": -1}}, None, None, "track_radius"),
        "array spec": (
            {
                **header,
                "arrays": {**header["arrays"], "cells/counts": {"dtype": "<f8", "shape": [1]}},
            },
            None,
            None,
            "header lists array cells/counts",
        ),
    }
    for name, (hdr, drop, replace, match) in cases.items():
        bad = tmp_path / f"{name}.npz"
        _rewrite(path, bad, hdr, drop, replace)
        with pytest.raises(MapFormatError, match=match):
            PanopticMap.load(bad)
    with pytest.raises(MapFormatError, match="no such"):
        PanopticMap.load(tmp_path / "missing.npz")
    not_zip = tmp_path / "text.npz"
    not_zip.write_text("hello")
    with pytest.raises(MapFormatError):
        PanopticMap.load(not_zip)


def test_corrupted_cell_values_are_rejected(sign_map, tmp_path):
    path = sign_map.save(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as npz:
        counts = npz["cells/counts"].copy()
    counts[0] = 0
    import io

    buf = io.BytesIO()
    np.lib.format.write_array(buf, counts)
    bad = tmp_path / "bad.npz"
    _rewrite(path, bad, replace={"cells/counts.npy": buf.getvalue()})
    with pytest.raises(MapFormatError, match="count"):
        PanopticMap.load(bad)


def test_flipped_byte_in_a_member_is_detected(sign_map, tmp_path):
    path = sign_map.save(tmp_path / "m.npz")
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("cells/evidence.npy")
    # inside the compressed payload of the member: zip's CRC-32 must catch it
    pos = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.compress_size // 2
    data[pos] ^= 0xFF
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(MapFormatError):
        PanopticMap.load(bad)


def test_panoptic_and_uncertainty_images(sign_map, tmp_path):
    layers = sign_map.layers()
    img = panoptic_image(sign_map)
    assert img.shape == (*layers.classes.shape, 3) and img.dtype == np.uint8
    # +y up: the last row of the layer is the first image row
    expected_top = sign_map.taxonomy.colorize(layers.classes[-1:])[0]
    np.testing.assert_array_equal(img[0], expected_top)
    unobserved = layers.classes[::-1] == VOID_ID
    assert np.all(img[unobserved] == 0)
    unc = uncertainty_image(sign_map, "latest")
    assert np.all(unc[unobserved] == 255)
    path = save_png(tmp_path / "p.png", img)
    np.testing.assert_array_equal(np.asarray(Image.open(path)), img)


def test_ros_map_server_export(sign_map, tmp_path):
    png, yml = export_ros_map(sign_map, tmp_path / "ros" / "map.yaml")
    meta = yaml.safe_load(yml.read_text())
    w = sign_map.window()
    assert meta["image"] == "map.png" and meta["mode"] == "trinary"
    assert meta["resolution"] == pytest.approx(0.1)
    assert meta["origin"] == pytest.approx([w.ix0 * 0.1, w.iy0 * 0.1, 0.0])
    img = np.asarray(Image.open(png))
    classes = sign_map.layers().classes[::-1]
    assert np.all(img[classes == VOID_ID] == ROS_UNKNOWN)
    assert np.all(img[np.isin(classes, [0, 1])] == ROS_FREE)
    assert np.all(img[np.isin(classes, [2, 3])] == ROS_OCCUPIED)
    assert (img == ROS_OCCUPIED).any() and (img == ROS_FREE).any()
    # map_server's trinary reading: occ = (255 - p) / 255 against the thresholds
    occ = (255 - img.astype(float)) / 255
    assert np.all((occ > meta["occupied_thresh"]) == (img == ROS_OCCUPIED))
    assert np.all((occ < meta["free_thresh"]) == (img == ROS_FREE))
    strict = ros_occupancy(sign_map, max_uncertainty=0.0)
    assert np.all(strict == ROS_UNKNOWN)
    with pytest.raises(ValueError, match="overlap"):
        ros_occupancy(sign_map, free_classes=["sign"], occupied_classes=["sign"])


def _with_arrays(path, dst, **arrays):
    import io

    replace = {}
    for name, arr in arrays.items():
        buf = io.BytesIO()
        np.lib.format.write_array(buf, arr)
        replace[f"{name}.npy"] = buf.getvalue()
    _rewrite(path, dst, replace=replace)
    return dst


def test_tile_and_cell_order_and_landmark_classes_are_checked(sign_map, tmp_path):
    path = sign_map.save(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as npz:
        arrays = {name: npz[name].copy() for name in npz.files if name != HEADER_NAME}
    offsets = arrays["tiles/offsets"]
    first = slice(offsets[0], offsets[1])
    assert offsets[1] - offsets[0] >= 2, "the test needs a tile with two cells"
    swapped = {
        f"cells/{n}": np.concatenate(
            [arrays[f"cells/{n}"][first][::-1], arrays[f"cells/{n}"][offsets[1] :]]
        )
        for n in ("ix", "iy", "counts", "evidence", "log_odds", "latest_alpha",
                  "latest_timestamp", "instances")
    }  # fmt: skip
    bad = _with_arrays(path, tmp_path / "cells.npz", **swapped)
    with pytest.raises(MapFormatError, match=r"sorted by \(iy, ix\)"):
        PanopticMap.load(bad)
    assert len(sign_map.landmarks) > 0
    stuff = np.zeros_like(arrays["landmarks/class_ids"])  # class 0: drivable
    bad = _with_arrays(path, tmp_path / "lm.npz", **{"landmarks/class_ids": stuff})
    with pytest.raises(MapFormatError, match="not a thing class"):
        PanopticMap.load(bad)


def test_same_map_same_bytes(sign_map, tmp_path):
    a = sign_map.save(tmp_path / "a.npz").read_bytes()
    b = sign_map.save(tmp_path / "b.npz").read_bytes()
    assert a == b


def test_from_raw_cells_refuses_lossy_values(sign_map):
    import dataclasses

    raw = sign_map.raw_cells()
    for change in (
        {"iy": raw.iy - 0.2},
        {"counts": np.full(raw.counts.shape, -1)},
        {"evidence": raw.evidence + 0.5},
    ):
        bad = dataclasses.replace(raw, **change)
        with pytest.raises(ValueError, match=next(iter(change))):
            PanopticMap.from_raw_cells(bad, sign_map.taxonomy, sign_map.resolution)


@pytest.mark.parametrize("band_rows", [1, 3, 7])
def test_images_drawn_in_bands_equal_the_whole_window(sign_map, monkeypatch, band_rows):
    import uplam.mapping.export as export

    w = sign_map.window()
    windows = [None, GridWindow(w.ix0 - 3, w.iy0 - 5, w.nx + 4, w.ny + 11, w.resolution)]
    whole = {}
    monkeypatch.setattr(export, "BAND_ROWS", 10**9)
    for window in windows:
        for method in ("evidential", "latest"):
            whole[window, method] = (
                panoptic_image(sign_map, method, window),
                uncertainty_image(sign_map, method, window),
                ros_occupancy(sign_map, method, window, max_uncertainty=0.5),
            )
    monkeypatch.setattr(export, "BAND_ROWS", band_rows)
    for (window, method), images in whole.items():
        banded = (
            panoptic_image(sign_map, method, window),
            uncertainty_image(sign_map, method, window),
            ros_occupancy(sign_map, method, window, max_uncertainty=0.5),
        )
        for got, want in zip(banded, images, strict=True):
            np.testing.assert_array_equal(got, want)
