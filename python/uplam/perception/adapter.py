"""Turn any segmentation network's output into uplam's evidential perception (numpy only).

A network with C output channels is adapted to the K classes of a taxonomy with a
:class:`ClassMapping`: each target class lists the source channels that make it up; every
channel not listed is void (no information). Two modes cover the two kinds of networks:

``"softmax"`` (networks trained with cross-entropy, e.g. public Cityscapes models):
    q = softmax(o) over the C channels; the group probability of class k is
    P_k = sum of q over its channels, P_void = 1 - sum_k P_k. Each group becomes one logit,
    its log-odds ``z_k = log P_k - log(1 - P_k)`` (P clipped to [eps, 1 - eps]), and
    :meth:`PerceptionImage.from_logits` with a void channel gives
    ``alpha_k = softplus(z_k) + 1 = 1 - log(1 - P_k)``: the evidence of a class grows
    without bound as its probability approaches 1 (at most -log(eps), 13.8 for eps = 1e-6)
    and is 0 for P_k = 0. Pixels whose largest group is void are invalid. Log-odds rather than
    raw logits make the evidence independent of the arbitrary offset of softmax logits and
    comparable between networks.
``"evidential"`` (networks trained with an evidential loss, whose raw outputs are evidence
logits): e_k = sum over the group's channels of softplus(o_c); alpha_k = e_k + 1; a pixel is
    invalid when the void group has the largest evidence.

Instance ids for thing classes come from :func:`connected_instances` (connected components of
the class map). Arrays are channel-last, ``(H, W, C)``; pass ``channels_first=True`` for a
network's ``(C, H, W)`` output.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import ndimage

from uplam import _core
from uplam.classes import VOID_ID, ClassTaxonomy
from uplam.data.perception_image import PerceptionImage, inverse_softplus

AdapterMode = Literal["softmax", "evidential"]
PROBABILITY_EPS = 1e-6


@dataclass(frozen=True)
class ClassMapping:
    """Target class id -> source channels of a network with ``num_source_channels`` outputs.

    groups[k]: the channels of target class k (k = 0 .. K-1); a class may have none (it then
    never gets evidence). A channel may belong to at most one class; unlisted channels are
    void.
    """

    groups: tuple[tuple[int, ...], ...]
    num_source_channels: int

    def __post_init__(self) -> None:
        groups = tuple(tuple(int(c) for c in g) for g in self.groups)
        object.__setattr__(self, "groups", groups)
        if not groups:
            raise ValueError("groups: expected at least one target class")
        seen: dict[int, int] = {}
        for k, group in enumerate(groups):
            for c in group:
                if not 0 <= c < self.num_source_channels:
                    raise ValueError(
                        f"groups[{k}]: channel {c} outside 0..{self.num_source_channels - 1}"
                    )
                if c in seen:
                    raise ValueError(f"channel {c} is mapped to classes {seen[c]} and {k}")
                seen[c] = k

    @classmethod
    def from_names(
        cls,
        taxonomy: ClassTaxonomy,
        mapping: Mapping[str, Iterable[int]],
        num_source_channels: int,
    ) -> ClassMapping:
        """From ``{class name: source channels}``; classes not named get no channels."""
        names = [c.name for c in taxonomy.classes]
        unknown = sorted(set(mapping) - set(names))
        if unknown:
            raise ValueError(f"mapping: unknown classes {unknown}; the taxonomy has {names}")
        return cls(tuple(tuple(mapping.get(n, ())) for n in names), num_source_channels)

    @property
    def num_classes(self) -> int:
        return len(self.groups)

    @property
    def void_channels(self) -> tuple[int, ...]:
        used = {c for g in self.groups for c in g}
        return tuple(c for c in range(self.num_source_channels) if c not in used)

    def channel_classes(self) -> np.ndarray:
        """(C,) int32: the target class of each source channel, -1 for void."""
        out = np.full(self.num_source_channels, -1, np.int32)
        for k, group in enumerate(self.groups):
            out[list(group)] = k
        return out


def softmax(logits: np.ndarray, axis: int = -1) -> np.ndarray:
    """Numerically stable softmax, float64."""
    x = np.asarray(logits, dtype=np.float64)
    x = x - x.max(axis=axis, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=axis, keepdims=True)


def group_probabilities(probabilities: np.ndarray, mapping: ClassMapping) -> np.ndarray:
    """(H, W, C) class probabilities -> (H, W, K + 1) float64: the K group sums, then void."""
    p = _channels(probabilities, mapping.num_source_channels, "probabilities")
    out = np.zeros((*p.shape[:2], mapping.num_classes + 1), dtype=np.float64)
    for k, group in enumerate(mapping.groups):
        if group:
            out[:, :, k] = p[:, :, list(group)].sum(axis=2)
    out[:, :, -1] = np.clip(1.0 - out[:, :, :-1].sum(axis=2), 0.0, 1.0)
    return out


def log_odds(p: np.ndarray, eps: float = PROBABILITY_EPS) -> np.ndarray:
    """log(p / (1 - p)) with p clipped to [eps, 1 - eps], float64."""
    q = np.clip(np.asarray(p, dtype=np.float64), eps, 1.0 - eps)
    return np.log(q) - np.log1p(-q)


def perception_from_group_probabilities(
    probabilities: np.ndarray,
    instance: np.ndarray | None = None,
    eps: float = PROBABILITY_EPS,
) -> PerceptionImage:
    """(H, W, K + 1) probabilities (K classes, then void) -> PerceptionImage.

    The logits are the per-class log-odds, alpha_k = softplus(log-odds) + 1 = 1 - log(1 - P_k);
    pixels whose largest probability is void are invalid (see the module docstring).
    """
    p = np.asarray(probabilities, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] < 2:
        raise ValueError(f"probabilities: expected shape (H, W, K + 1), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("probabilities: contains NaN or inf")
    return PerceptionImage.from_logits(
        log_odds(p, eps).astype(np.float32), instance, void_channel=True
    )


def adapt_logits(
    logits: np.ndarray,
    mapping: ClassMapping,
    mode: AdapterMode = "softmax",
    *,
    channels_first: bool = False,
    instance: np.ndarray | None = None,
    eps: float = PROBABILITY_EPS,
) -> PerceptionImage:
    """A network's (H, W, C) logits -> evidential :class:`PerceptionImage` with K classes.

    mode: ``"softmax"`` or ``"evidential"`` (see the module docstring). instance: optional
    (H, W) int ids; see :func:`connected_instances` to derive them from the result.
    """
    raw = np.asarray(logits)
    if channels_first:
        if raw.ndim != 3:
            raise ValueError(f"logits: expected shape (C, H, W), got {raw.shape}")
        raw = np.moveaxis(raw, 0, -1)
    raw = _channels(raw, mapping.num_source_channels, "logits")
    if not np.all(np.isfinite(raw)):
        raise ValueError("logits: contains NaN or inf")
    if mode not in ("softmax", "evidential"):
        raise ValueError(f"mode: expected 'softmax' or 'evidential', got {mode!r}")
    # the per-pixel sums over the C channels are Rust (parallel, one pass per pixel): in
    # float64 numpy they took 150-300 ms for a KITTI-sized image of 19 channels
    if raw.dtype not in (np.float32, np.float64):
        raw = raw.astype(np.float64)
    raw = np.ascontiguousarray(raw)
    group = mapping.channel_classes()
    if mode == "softmax":
        probabilities = _core.group_probabilities(raw, group, mapping.num_classes)
        return perception_from_group_probabilities(probabilities, instance, eps)
    grouped = _core.group_evidence(raw, group, mapping.num_classes)  # "evidential"
    valid = np.argmax(grouped, axis=2) != mapping.num_classes
    if not mapping.void_channels:
        valid[:] = True
    alpha = (grouped[:, :, :-1] + 1.0).astype(np.float32)
    class_logits = inverse_softplus(grouped[:, :, :-1]).astype(np.float32)
    inst = np.zeros(raw.shape[:2], np.int32) if instance is None else instance
    return PerceptionImage(alpha=alpha, instance=inst, valid=valid, logits=class_logits)


def connected_instances(
    class_map: np.ndarray,
    thing_ids: Sequence[int],
    min_pixels: int = 1,
    connectivity: int = 8,
) -> np.ndarray:
    """Instance ids (H, W) int32 from connected components of each thing class.

    class_map: (H, W) uint8 class ids (``VOID_ID`` = void); thing_ids: the classes that get
    instances. Components are numbered 1, 2, ... over all thing classes in the order given,
    then by the scan order of scipy.ndimage.label; components smaller than ``min_pixels`` keep
    their class but get id 0. connectivity: 4 or 8.
    """
    labels = np.asarray(class_map)
    if labels.ndim != 2:
        raise ValueError(f"class_map: expected shape (H, W), got {labels.shape}")
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity: expected 4 or 8, got {connectivity}")
    structure = ndimage.generate_binary_structure(2, 1 if connectivity == 4 else 2)
    out = np.zeros(labels.shape, dtype=np.int32)
    next_id = 1
    for thing in thing_ids:
        if int(thing) == VOID_ID:
            raise ValueError("thing_ids: void cannot have instances")
        components, count = ndimage.label(labels == thing, structure=structure)
        if count == 0:
            continue
        sizes = np.bincount(components.ravel(), minlength=count + 1)
        keep = np.flatnonzero(sizes >= max(1, min_pixels))
        keep = keep[keep > 0]
        ids = np.zeros(count + 1, dtype=np.int32)
        ids[keep] = np.arange(next_id, next_id + keep.size, dtype=np.int32)
        out += ids[components]
        next_id += keep.size
    return out


def _channels(arr: np.ndarray, channels: int, name: str) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim != 3 or a.shape[2] != channels:
        raise ValueError(f"{name}: expected shape (H, W, {channels}), got {a.shape}")
    return a
