"""TwinLiteNet and ESPNetv2 on real KITTI frames: strict loading and sanity figures."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from uplam.classes import PAPER_TAXONOMY  # noqa: E402
from uplam.datasets.kitti import KittiRawDataset  # noqa: E402
from uplam.perception.networks.checkpoints import (  # noqa: E402
    load_espnetv2,
    load_twinlitenet,
    read_state_dict,
)
from uplam.perception.networks.espnetv2 import ESPNetv2Segmentation  # noqa: E402
from uplam.perception.networks.twinlitenet import TwinLiteNet  # noqa: E402
from uplam.perception.providers import resolve_perception  # noqa: E402
from uplam.perception.street import (  # noqa: E402
    StreetPerception,
    fuse_street_probabilities,
    street_perception_image,
)

TWIN = "twinlitenet_bdd100k_best.pth"
ESP = "espnetv2_s2.0_cityscapes_1024x512.pth"
DRIVE = "data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync"
# the three traffic lights visible in the last frame (pixel u, v; checked by eye)
LAST_FRAME_LIGHTS = ((273, 100), (447, 142), (622, 92))


def _listing(path: Path) -> dict[str, tuple[int, ...]]:
    shapes = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, shape, _dtype = line.split("\t")
        shapes[name] = tuple(int(x) for x in re.findall(r"\d+", shape))
    return shapes


@pytest.mark.parametrize(
    ("checkpoint", "factory", "prefix"),
    [(TWIN, TwinLiteNet, "module."), (ESP, ESPNetv2Segmentation, "")],
)
def test_definitions_match_the_key_listings(shared_dir, checkpoint, factory, prefix) -> None:
    listing = _listing(shared_dir / "weights" / checkpoint.replace(".pth", ".keys.txt"))
    ours = {prefix + k: tuple(v.shape) for k, v in factory().state_dict().items()}
    assert ours == listing


def test_strict_loading_of_both_checkpoints(shared_dir) -> None:
    weights = shared_dir / "weights"
    twin = load_twinlitenet(weights / TWIN)
    esp = load_espnetv2(weights / ESP)
    assert not twin.training and not esp.training
    state = read_state_dict(weights / TWIN)
    loaded = twin.state_dict()
    # loaded as stored, apart from subnormal weights flushed to zero
    for key, value in state.items():
        ours = loaded[key.removeprefix("module.")]
        tiny = torch.finfo(torch.float32).tiny if value.is_floating_point() else 0
        keep = (
            value.abs() >= tiny if value.is_floating_point() else torch.ones_like(value, dtype=bool)
        )
        assert torch.equal(ours[keep], value[keep])
    with pytest.raises(ValueError, match="not a TwinLiteNet checkpoint"):
        load_twinlitenet(weights / ESP)
    with pytest.raises(FileNotFoundError):
        load_espnetv2(weights / "missing.pth")


@pytest.fixture(scope="module")
def street(shared_dir) -> StreetPerception:
    w = shared_dir / "weights"
    return StreetPerception(w / TWIN, w / ESP)


@pytest.fixture(scope="module")
def drive(shared_dir) -> KittiRawDataset:
    return KittiRawDataset(shared_dir / DRIVE)


@pytest.fixture(scope="module")
def outputs(street, drive) -> dict[int, dict[str, np.ndarray]]:
    return {i: street.network_probabilities(drive.load_image(i)) for i in (0, 77)}


def _lower_middle(mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    return mask[int(0.75 * h) :, int(0.3 * w) : int(0.7 * w)]


def test_espnetv2_on_a_real_image(outputs) -> None:
    q = outputs[0]["cityscapes"]
    assert q.shape == (375, 1242, 20)
    assert q.sum(axis=2) == pytest.approx(np.ones((375, 1242)), abs=1e-5)
    road = q.argmax(axis=2) == 0
    assert _lower_middle(road).mean() > 0.5
    assert road[: 375 // 4].mean() < 0.05


def test_twinlitenet_finds_the_ego_lane_lines(outputs) -> None:
    lanes = outputs[0]["lanes"] > 0.5
    # the solid/dashed lines left and right of the ego lane in frame 0
    assert lanes[230:375, 420:560].sum() > 300
    assert lanes[240:345, 700:840].sum() > 300
    assert lanes[: 375 // 3].sum() == 0  # none in the sky or on the bridge
    on_ground = np.isin(outputs[0]["cityscapes"].argmax(axis=2)[lanes], [0, 1])
    assert on_ground.mean() > 0.95


def test_fused_perception_sanity(outputs) -> None:
    o = outputs[0]
    per = street_perception_image(
        fuse_street_probabilities(o["drivable"], o["lanes"], o["cityscapes"])
    )
    classes = per.class_map()
    drivable = classes == PAPER_TAXONOMY.id_of("drivable")
    assert _lower_middle(drivable).mean() > 0.5
    assert drivable[: 375 // 4].mean() < 0.05
    assert (classes == PAPER_TAXONOMY.id_of("marking")).sum() > 1000
    u = per.uncertainty
    assert np.all((u > 0.2) & (u <= 1.0))
    # confident road is less uncertain than void sky
    assert np.median(u[drivable]) < np.median(u[:40][~per.valid[:40]])


def test_traffic_lights_of_the_last_frame_are_detected(outputs) -> None:
    o = outputs[77]
    per = street_perception_image(
        fuse_street_probabilities(o["drivable"], o["lanes"], o["cityscapes"])
    )
    light = per.class_map() == PAPER_TAXONOMY.id_of("light")
    ids = set()
    for u, v in LAST_FRAME_LIGHTS:
        box = (slice(v - 8, v + 9), slice(u - 8, u + 9))
        found = np.unique(per.instance[box][light[box]])
        assert found.size and found[0] > 0, f"no light instance near ({u}, {v})"
        ids.update(found.tolist())
    assert len(ids) >= 3  # three separate instances


def test_provider_spec_resolves(shared_dir, drive) -> None:
    w = shared_dir / "weights"
    provider = resolve_perception(f"twinlitenet:{w / TWIN},espnetv2:{w / ESP}")
    assert isinstance(provider, StreetPerception)
    with pytest.raises(ValueError, match="needs a checkpoint path"):
        resolve_perception(f"twinlitenet:,espnetv2:{w / ESP}")
