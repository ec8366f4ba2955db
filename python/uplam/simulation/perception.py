"""Simulated evidential perception: ground-truth label image -> per-pixel logits (SPEC 1).

The simulated network outputs K + 1 logits per pixel (the K classes, void last); the void
decision is the argmax, evidence ``alpha = softplus(o) + 1`` over the K class channels,
``u = K / S``; the same logits give the softmax probabilities of the log-odds baseline
(:meth:`uplam.data.PerceptionImage.from_logits` with ``void_channel=True``).

Error model, per frame (seeded per frame, so frames can be generated in any order):

1. Label perturbations. Each visible landmark is detected with probability
   ``(1 - landmark_miss_probability) * (1 - exp(-area / landmark_half_area_px))`` (small, far
   or occluded plates are missed; a missed one is predicted as void). Detected instances get
   per-frame ids (1..n in random order, as a network's instance head would) and their masks
   grow by 0..``leak_px`` pixels, where the thing class takes a 0.55 share of the score, so
   points on the pole or facade behind a sign inherit its class and id. A Poisson number (mean
   ``false_detections_per_frame``) of spurious sign/light ellipses (radii 1.5-5 px, aspect
   0.8-1.6) appear on background. On confusable surfaces (sidewalk, bike path, parking bay) the
   drivable class takes a score ``confusion_score`` in regions covering about
   ``confusion_fraction`` of each (6 %, 15 %, 30 % by default: asphalt parking bays look most
   like road), else 0.25.
   The regions follow a smooth field anchored in the world (a 1 m grid with 4 m
   correlation, so the same stretch of pavement is confused from frame to frame) mixed with
   a per-frame field (0.8 : 0.6).
2. Scores s_c: the perturbed one-hot labels, Gaussian-blurred by ``blur_sigma_px``: mixed
   scores at class boundaries, thin or small far structures fade.
3. Noise n_c: smooth Gaussian fields (correlation ``noise_correlation_px``) with
   ``sigma(d) = score_noise * (1 + d / noise_distance_m)``, d the pixel's depth (capped at
   60 m; sky counts as 10 m, as networks find sky easy), scaled per class by its presence
   within about 8 px (down to 15 % for absent stuff classes and 3 % for absent signs and
   lights): a network confuses what is there or next to it (road vs pavement, marking vs
   road, a sign vs its background), it does not hallucinate classes at random places.
4. Prediction: noisy scores ``x_c = 2 (s_c + n_c) - 1``, predicted class w = argmax x.
5. Calibrated evidence: the simulated network knows how noisy its view is, not the
   realized noise: its uncertainty is the probability that w is wrong under the noise,
   ``p_err = sum_{c != w} Phi((s_c - s_w) / sigma_cw)`` (sigma_cw: the spread of
   n_c - n_w), times a smooth log-normal miscalibration factor (``miscalibration_log_sigma``,
   regions of over- and under-confidence), within [``min_uncertainty``,
   ``max_uncertainty``]. The class evidence ``E = K / u - K`` is split among the channels as
   ``softmax(evidence_sharpness * x)``; each logit is the inverse softplus of its share, so
   ``u = K / S`` holds exactly and the argmax of the logits is w (Rust:
   ``uplam._core.evidential_logits``).

Evidence is therefore low where errors are frequent (boundaries, distance, thin markings),
and u matches the error rate where the labels were not perturbed (tested). Perturbed labels
are what the network cannot know: confused pavement (predicted drivable with u around
0.2-0.4, against about 0.01 on road), mask leaks, missed and false detections; there it is
more wrong than its u says, as real networks are. Instance ids are kept only where the
argmax is sign or light.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, special

from uplam import _core
from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.config.simulation import PerceptionSimConfig
from uplam.data import PerceptionImage
from uplam.simulation.camera import CameraRender
from uplam.simulation.materials import DRIVABLE, LIGHT, SIGN, Material, confusable_lut
from uplam.simulation.noise import coarse_noise, smooth_noise, subsample
from uplam.simulation.world import World

K = PAPER_TAXONOMY.num_classes
VOID_CHANNEL = K
MAX_ERROR_DISTANCE_M = 60.0
SKY_DISTANCE_M = 10.0
WORLD_FIELD_CELL_M = 1.0
WORLD_FIELD_CORRELATION_M = 4.0
CONFUSABLE_ORDER = (Material.SIDEWALK, Material.BIKE_LANE, Material.PARKING)
"""The materials ``confusion_fraction`` lists, in its order."""
LEAK_THING_SHARE = 0.55
SUPPORT_RADIUS_PX = 8
NOISE_FLOOR = np.array([0.15, 0.15, 0.03, 0.03, 0.15], dtype=np.float32)
"""Share of the score noise a class gets where it is absent nearby (sign, light: rare)."""
FALSE_DETECTION_SCORE = 0.8
BLUR_TRUNCATE = 3.0


class PerceptionSimulator:
    """Turns label images of one town into :class:`PerceptionImage` (see the module doc)."""

    def __init__(self, config: PerceptionSimConfig, world: World) -> None:
        self.config = config
        self._confusable = confusable_lut()
        # per material: the threshold a unit-variance field exceeds on that share of area
        self._threshold = np.full(256, np.inf, dtype=np.float32)
        for mat, frac in zip(CONFUSABLE_ORDER, config.confusion_fraction, strict=True):
            self._threshold[int(mat)] = (
                np.inf if frac <= 0.0 else -np.inf if frac >= 1.0 else special.ndtri(1.0 - frac)
            )
        # the world-anchored confusion field over the town, 1 m cells
        x0, x1, y0, y1 = world.window.extent
        self._field_origin = (x0, y0)
        nx = int(np.ceil((x1 - x0) / WORLD_FIELD_CELL_M)) + 1
        ny = int(np.ceil((y1 - y0) / WORLD_FIELD_CELL_M)) + 1
        rng = np.random.default_rng(np.random.SeedSequence([world.seed, 0xC0F5]))
        corr = WORLD_FIELD_CORRELATION_M / WORLD_FIELD_CELL_M
        white = rng.standard_normal((ny, nx)).astype(np.float32)
        self._world_field = ndimage.gaussian_filter(white, corr, mode="wrap") * np.float32(
            np.sqrt(4.0 * np.pi) * corr
        )

    def _world_field_at(self, xy: np.ndarray) -> np.ndarray:
        col = np.floor((xy[..., 0] - self._field_origin[0]) / WORLD_FIELD_CELL_M).astype(np.int64)
        row = np.floor((xy[..., 1] - self._field_origin[1]) / WORLD_FIELD_CELL_M).astype(np.int64)
        ny, nx = self._world_field.shape
        return self._world_field[np.clip(row, 0, ny - 1), np.clip(col, 0, nx - 1)]

    def perceive(
        self,
        classes: np.ndarray,
        instances: np.ndarray,
        render: CameraRender,
        rng: np.random.Generator,
    ) -> PerceptionImage:
        """classes (H, W) uint8 (VOID_ID = void), instances (H, W) int32 ground-truth ids,
        render: the same view's render (depth, materials, hit points) -> PerceptionImage."""
        cfg = self.config
        h, w = classes.shape
        label = classes.astype(np.int64)
        label[classes == VOID_ID] = VOID_CHANNEL
        sky = ~np.isfinite(render.depth)
        dist = np.where(sky, SKY_DISTANCE_M, np.minimum(render.depth, MAX_ERROR_DISTANCE_M))
        dist = dist.astype(np.float32)

        # 1a. detections of ground-truth landmarks
        gt_ids = np.unique(instances[instances > 0])
        areas = np.bincount(instances.ravel(), minlength=int(gt_ids.max(initial=0)) + 1)
        draws = rng.random(len(gt_ids))
        p_detect = (1.0 - cfg.landmark_miss_probability) * (
            1.0 - np.exp(-areas[gt_ids] / cfg.landmark_half_area_px)
        )
        detected = gt_ids[draws < p_detect]
        missed = gt_ids[draws >= p_detect]
        if len(missed):
            label[np.isin(instances, missed)] = VOID_CHANNEL
        scores = np.zeros((h, w, K + 1), dtype=np.float32)
        np.put_along_axis(scores, label[:, :, None], 1.0, axis=2)

        # 1b. confusable pavement
        confusable = self._confusable[render.material] & (label == VOID_CHANNEL)
        frame_field = smooth_noise(rng, (h, w), 1, 4.0 * cfg.noise_correlation_px)[:, :, 0]
        rows, cols = np.nonzero(confusable)
        if rows.size:
            world_field = self._world_field_at(render.point[rows, cols, :2])
            z = 0.8 * world_field + 0.6 * frame_field[rows, cols]
            confused = z > self._threshold[render.material[rows, cols]]
            c = np.where(confused, cfg.confusion_score, 0.25).astype(np.float32)
            scores[rows, cols, DRIVABLE] = c
            scores[rows, cols, VOID_CHANNEL] = 1.0 - c

        # 1c. instance masks with per-frame ids, leaking at the border
        out_instance = np.zeros((h, w), dtype=np.int32)
        order = rng.permutation(len(detected)) + 1
        leaks = rng.integers(0, cfg.leak_px + 1, size=len(detected))
        for gt_id, new_id, leak in zip(detected, order, leaks, strict=True):
            mask = instances == gt_id
            thing = int(classes[mask][0])
            grown = _dilate(mask, int(leak))
            ring = grown & ~mask
            if ring.any():
                scores[ring] *= 1.0 - LEAK_THING_SHARE
                scores[ring, thing] += LEAK_THING_SHARE
            out_instance[grown] = new_id
        next_id = len(detected) + 1

        # 1d. false detections on background
        n_false = int(rng.poisson(cfg.false_detections_per_frame))
        background = np.flatnonzero((label == VOID_CHANNEL).ravel() & ~sky.ravel())
        for _ in range(n_false):
            if background.size == 0:
                break
            center = int(background[rng.integers(background.size)])
            cy, cx = divmod(center, w)
            rx = float(rng.uniform(1.5, 5.0))
            ry = rx * float(rng.uniform(0.8, 1.6))
            thing = SIGN if rng.random() < 0.7 else LIGHT
            yy, xx = np.ogrid[:h, :w]
            blob = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1.0
            scores[blob] *= 1.0 - FALSE_DETECTION_SCORE
            scores[blob, thing] += FALSE_DETECTION_SCORE
            out_instance[blob] = next_id
            next_id += 1

        # 2. boundary blur
        if cfg.blur_sigma_px > 0:
            scores = _core.gaussian_blur(scores, cfg.blur_sigma_px, BLUR_TRUNCATE)
        # 3. noise growing with distance, on the classes present nearby (coarse grid)
        noise, factor = coarse_noise(rng, (h, w), K + 1, cfg.noise_correlation_px)
        presence = _presence(scores, factor, noise.shape[:2])
        # 4. miscalibration: a smooth log-normal factor on u (coarse grid)
        fluct, calib_factor = coarse_noise(rng, (h, w), 1, 2.0 * cfg.noise_correlation_px)
        s = cfg.miscalibration_log_sigma
        calibration = np.exp(s * fluct[:, :, 0] - 0.5 * s * s).astype(np.float32)
        # 5. noisy scores, calibrated evidence, logits and the argmax (Rust, per pixel)
        logits, alpha, winner = _core.evidential_logits(
            np.ascontiguousarray(scores, dtype=np.float32),
            dist,
            noise,
            presence,
            factor,
            calibration,
            calib_factor,
            cfg.score_noise,
            cfg.noise_distance_m,
            cfg.min_uncertainty,
            cfg.max_uncertainty,
            cfg.evidence_sharpness,
        )
        out_instance[(winner != SIGN) & (winner != LIGHT)] = 0
        return PerceptionImage(
            alpha=alpha, instance=out_instance, valid=winner != VOID_CHANNEL, logits=logits
        )


def _presence(scores: np.ndarray, factor: int, shape: tuple[int, int]) -> np.ndarray:
    """(hc, wc, C) on the noise's coarse grid: NOISE_FLOOR + (1 - NOISE_FLOOR) x how much of
    each class lies within about SUPPORT_RADIUS_PX pixels (the blurred scores at the block
    centers, smoothed, doubled and clipped to [0, 1])."""
    blocks = subsample(scores, factor, shape)
    sigma = max(SUPPORT_RADIUS_PX / (2.0 * factor), 0.5)
    blocks = ndimage.gaussian_filter(blocks, (sigma, sigma, 0.0), mode="nearest")
    np.clip(blocks * 2.0, 0.0, 1.0, out=blocks)
    blocks *= 1.0 - NOISE_FLOOR
    blocks += NOISE_FLOOR
    return blocks


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by ``radius`` pixels (3x3 cross steps), computed on the mask's box."""
    if radius <= 0:
        return mask
    rows, cols = np.nonzero(mask)
    r0, r1 = max(rows.min() - radius, 0), min(rows.max() + radius + 1, mask.shape[0])
    c0, c1 = max(cols.min() - radius, 0), min(cols.max() + radius + 1, mask.shape[1])
    out = np.zeros_like(mask)
    out[r0:r1, c0:c1] = ndimage.binary_dilation(mask[r0:r1, c0:c1], iterations=radius)
    return out
