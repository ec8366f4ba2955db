"""The generated town: determinism, layout, ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from simulation_support import small_config
from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.config.simulation import TownConfig
from uplam.simulation import Material, SyntheticDrive, generate_world
from uplam.simulation.materials import LIGHT, SIGN
from uplam.simulation.objects import FOOTPRINT_MARGIN_M, landmark_footprint


@pytest.fixture(scope="module")
def town() -> object:
    return generate_world(small_config().town, 0)


def test_same_seed_same_town_and_frames():
    a = SyntheticDrive(small_config(seed=4, frames=3))
    b = SyntheticDrive(small_config(seed=4, frames=3))
    assert a.world.materials.tobytes() == b.world.materials.tobytes()
    for key, arr in a.world.objects.arrays().items():
        assert arr.tobytes() == b.world.objects.arrays()[key].tobytes(), key
    assert a.gt_poses.tobytes() == b.gt_poses.tobytes()
    # frame 2 first in one drive and last in the other: frames do not depend on the order
    fb2 = b[2]
    for i in (0, 1, 2):
        fa = a[i]
        fb = fb2 if i == 2 else b[i]
        assert fa.points.tobytes() == fb.points.tobytes()
        assert fa.images["front"].tobytes() == fb.images["front"].tobytes()
        pa, pb = fa.perception["front"], fb.perception["front"]
        assert pa.logits.tobytes() == pb.logits.tobytes()
        assert pa.instance.tobytes() == pb.instance.tobytes()
    ga, gb = a.gt_map, b.gt_map
    assert ga.classes.tobytes() == gb.classes.tobytes()
    assert ga.instances.tobytes() == gb.instances.tobytes()


def test_different_seeds_different_towns():
    cfg = small_config().town
    a, b = generate_world(cfg, 1), generate_world(cfg, 2)
    assert a.window != b.window or a.materials.tobytes() != b.materials.tobytes()
    ca = np.array([lm.center for lm in a.landmarks])
    cb = np.array([lm.center for lm in b.landmarks])
    assert ca.shape != cb.shape or not np.allclose(ca, cb)


def test_default_town_layout():
    world = generate_world(TownConfig(), 0)
    net = world.network
    assert len(net.intersections) >= 2
    assert any(r.curved for r in net.roads) and any(not r.curved for r in net.roads)
    assert any(r.lanes_per_direction >= 2 for r in net.roads)
    present = set(np.unique(world.materials).tolist())
    for mat in (
        Material.ASPHALT,
        Material.PAINT,
        Material.CURB,
        Material.SIDEWALK,
        Material.BIKE_LANE,
        Material.PARKING,
        Material.GRASS,
        Material.BUILDING,
    ):
        assert int(mat) in present, mat.name
    kinds = set(world.objects.object_kind)
    assert {"building", "car", "tree", "sign_post", "signal_pole"} <= kinds
    classes = {lm.class_id for lm in world.landmarks}
    assert classes == {SIGN, LIGHT}
    assert any(j.signalized for j in net.junctions)


def test_landmarks_have_realistic_sizes_and_heights(town):
    for lm in town.landmarks:
        _, _, half_depth, half_width, _, z0, z1 = lm.box
        if lm.class_id == SIGN:
            assert 2.0 <= z0 <= 2.4 + 1e-9
            assert 0.6 - 1e-9 <= 2 * half_width <= 0.9 + 1e-9
            assert 0.6 - 1e-9 <= z1 - z0 <= 0.9 + 1e-9
            assert 2 * half_depth == pytest.approx(0.04)
        else:
            assert z0 in (pytest.approx(2.3), pytest.approx(4.7))
            assert z1 - z0 == pytest.approx(0.95)


def test_ground_truth_map(town):
    gt = town.ground_truth()
    assert gt.window.resolution == pytest.approx(0.10)
    assert gt.known.all()
    ids = set(np.unique(gt.instances).tolist()) - {0}
    assert ids == {lm.id for lm in town.landmarks}
    assert len(gt.landmarks) == len(town.landmarks)
    present = set(np.unique(gt.classes).tolist())
    assert {0, 1, 2, 3, VOID_ID} <= present
    # confusable surfaces are void
    for mat in (Material.SIDEWALK, Material.BIKE_LANE, Material.PARKING):
        cells = (town.materials == mat) & (gt.instances == 0)
        if cells.any():
            assert np.all(gt.classes[cells] == VOID_ID)
    # instance cells carry their landmark's class; the footprint holds the center
    res = gt.window.resolution
    for lm in town.landmarks:
        cells = gt.instances == lm.id
        assert np.all(gt.classes[cells] == lm.class_id)
        rows, cols, _ = gt.window.rows_cols(lm.center[None, :2])
        assert gt.instances[rows[0], cols[0]] == lm.id
        # footprint: the cells the plate's projection touches, at least as long as the plate
        # and (for the exact projection) at most one cell more than its extent each way
        _, _, half_depth, half_width, yaw, _, _ = lm.box
        fr, fc = landmark_footprint(gt.window, lm)
        assert cells.sum() >= (2 * half_width / res) * 0.9
        assert len(fr) >= cells.sum()
        if FOOTPRINT_MARGIN_M == 0.0:
            c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
            ext_x = 2 * (half_depth * c + half_width * s)
            ext_y = 2 * (half_depth * s + half_width * c)
            assert np.ptp(fc) + 1 <= ext_x / res + 2 and np.ptp(fr) + 1 <= ext_y / res + 2


def test_taxonomy_matches_paper():
    assert PAPER_TAXONOMY.id_of("drivable") == 0
    assert PAPER_TAXONOMY.id_of("sign") == SIGN and PAPER_TAXONOMY.id_of("light") == LIGHT


def test_too_small_grid_is_a_clear_error():
    with pytest.raises(ValueError, match="intersection"):
        generate_world(TownConfig(grid_x=2, grid_y=2), 0)


def test_drive_pickles_as_its_configuration():
    import pickle

    drive = SyntheticDrive(small_config(seed=6, frames=2))
    clone = pickle.loads(pickle.dumps(drive))
    assert clone.config == drive.config
    assert clone[1].points.tobytes() == drive[1].points.tobytes()


def _frame_digest(drive, index, queue):
    import hashlib

    frame = drive[index]
    queue.put(hashlib.sha1(frame.points.tobytes() + frame.images["front"].tobytes()).hexdigest())


@pytest.mark.skipif(
    "fork" not in __import__("multiprocessing").get_all_start_methods(), reason="no fork"
)
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_frames_work_in_a_forked_child():
    """Rust thread pools do not survive fork; the simulation uses a per-process pool."""
    import hashlib
    import multiprocessing

    drive = SyntheticDrive(small_config(seed=8, frames=3))
    drive[0]  # the parent's pool is running now
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_frame_digest, args=(drive, 1, queue))
    child.start()
    try:
        digest = queue.get(timeout=60)
    finally:
        child.join(10)
        if child.is_alive():
            child.kill()
    frame = drive[1]
    expected = hashlib.sha1(frame.points.tobytes() + frame.images["front"].tobytes()).hexdigest()
    assert digest == expected
