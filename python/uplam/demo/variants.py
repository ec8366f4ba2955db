"""The localization variants of the demo (paper Tables IV-VI) and which of them coincide.

| key | weight (``uplam.localization.ablations``) | table |
| --- | --- | --- |
| ``miou`` | mIoU_K, plain (the baseline) | IV, V |
| ``regularizer`` | exp(r mIoU_K) (``miou+reg``) | IV |
| ``uncertainty`` | exp(r mIoU_K), cells weighted by 1 / u~ (``miou+reg+unc``) | IV |
| ``full`` | + exp(r mIoU_L) of the landmark instances (the method) | IV, VI |
| ``cosine``, ``accuracy`` | the other weight metrics, plain | V |
| ``r1`` ... ``r20`` | ``full`` with r = 1, 5, 10, 15, 20 | VI |

``regularizer`` and ``uncertainty`` use the configured ``localization.regularizer_r`` (10 by
default), so with the defaults ``full`` and ``r10`` are the same configuration: the demo
runs it once and reports it under both keys (:func:`shared_variants`).
"""

from __future__ import annotations

from uplam.config.models import LocalizationConfig
from uplam.localization.ablations import ablation_config

REGULARIZER_SWEEP: tuple[float, ...] = (1.0, 5.0, 10.0, 15.0, 20.0)
"""SPEC 4's sweep of r; keys ``r1`` ... ``r20``."""

_ABLATION_OF: dict[str, str] = {
    "miou": "miou",
    "regularizer": "miou+reg",
    "uncertainty": "miou+reg+unc",
    "full": "full",
    "cosine": "cosine",
    "accuracy": "accuracy",
}

VARIANTS: tuple[str, ...] = (
    *_ABLATION_OF,
    *(f"r{int(r)}" for r in REGULARIZER_SWEEP),
)
"""Every localization key of ``metrics.json``, in report order."""

ABLATION_TABLE: tuple[tuple[str, str], ...] = (
    ("miou", "Semantic mIoU_K (baseline)"),
    ("regularizer", "+ Regularizer"),
    ("uncertainty", "+ Perception uncertainty"),
    ("full", "+ Instance mIoU_L (full)"),
)
WEIGHT_TABLE: tuple[tuple[str, str], ...] = (
    ("cosine", "Cosine similarity"),
    ("accuracy", "Accuracy"),
    ("miou", "mIoU (baseline)"),
)
REGULARIZER_TABLE: tuple[tuple[str, str], ...] = tuple(
    (f"r{int(r)}", f"r = {int(r)}") for r in REGULARIZER_SWEEP
)


def variant_configs(base: LocalizationConfig) -> dict[str, LocalizationConfig]:
    """The ``localization`` section of every variant, from ``base`` (particles, noise, ...)."""
    out = {key: ablation_config(name, base) for key, name in _ABLATION_OF.items()}
    for r in REGULARIZER_SWEEP:
        out[f"r{int(r)}"] = ablation_config("full", base, regularizer_r=r)
    return out


def shared_variants(configs: dict[str, LocalizationConfig]) -> dict[str, str]:
    """variant -> the first variant (in ``configs`` order) with an identical configuration;
    a variant maps to itself when it is the first of its kind."""
    first: dict[str, str] = {}
    out: dict[str, str] = {}
    for key, cfg in configs.items():
        sig = cfg.model_dump_json()
        out[key] = first.setdefault(sig, key)
    return out
