"""Named weight variants of SPEC 4, for ablation studies.

Each maps to overrides of the ``localization`` section:

| name | weight |
| --- | --- |
| ``miou`` | mIoU_K (the baseline) |
| ``miou+reg`` | exp(r mIoU_K) |
| ``miou+reg+unc`` | exp(r mIoU_K), cells weighted by 1 / u~ |
| ``full`` | exp(r mIoU_K) + exp(r mIoU_L), cells weighted by 1 / u~ (the method) |
| ``cosine`` | the per-class cosine similarity, plain |
| ``accuracy`` | the cell accuracy, plain |

The regularizer r is ``localization.regularizer_r`` (SPEC 4 sweeps 1, 5, 10, 15, 20).
"""

from __future__ import annotations

from typing import Any

from uplam.config.models import LocalizationConfig

_PLAIN = {"use_regularizer": False, "use_uncertainty": False, "use_instances": False}

ABLATIONS: dict[str, dict[str, Any]] = {
    "miou": {"weight_metric": "miou", **_PLAIN},
    "miou+reg": {"weight_metric": "miou", **_PLAIN, "use_regularizer": True},
    "miou+reg+unc": {
        "weight_metric": "miou",
        **_PLAIN,
        "use_regularizer": True,
        "use_uncertainty": True,
    },
    "full": {
        "weight_metric": "miou",
        "use_regularizer": True,
        "use_uncertainty": True,
        "use_instances": True,
    },
    "cosine": {"weight_metric": "cosine", **_PLAIN},
    "accuracy": {"weight_metric": "accuracy", **_PLAIN},
}


def ablation_config(
    name: str, base: LocalizationConfig | None = None, regularizer_r: float | None = None
) -> LocalizationConfig:
    """``base`` (default: the defaults) with the switches of ablation ``name``."""
    if name not in ABLATIONS:
        raise ValueError(f"ablation: expected one of {', '.join(ABLATIONS)}, got {name!r}")
    update = dict(ABLATIONS[name])
    if regularizer_r is not None:
        update["regularizer_r"] = float(regularizer_r)
    data = (base or LocalizationConfig()).model_dump()
    data.update(update)
    return LocalizationConfig.model_validate(data)
