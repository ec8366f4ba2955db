"""Strict loading of the public TwinLiteNet and ESPNetv2 checkpoints into uplam's definitions.

Checkpoints are read with ``torch.load(..., weights_only=True)`` (tensors only, never
arbitrary pickled objects) onto the CPU, and loaded with ``strict=True``: every parameter and
buffer must match by name and shape. The only rewrite is removing a ``module.`` prefix that
``torch.nn.DataParallel`` puts on every key (the TwinLiteNet release has it).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from uplam.perception.networks.espnetv2 import ESPNetv2Segmentation
from uplam.perception.networks.twinlitenet import TwinLiteNet

DATA_PARALLEL_PREFIX = "module."


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint file (a plain state dict, or one under ``state_dict``)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or non-tensor files
        raise ValueError(f"{p}: not a readable PyTorch checkpoint ({exc})") from exc
    nested = data.get("state_dict") if isinstance(data, Mapping) else None
    if isinstance(nested, Mapping):
        data = nested
    if not isinstance(data, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in data.items()
    ):
        raise ValueError(f"{p}: expected a state dict of named tensors")
    return dict(data)


def strip_prefix(state: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """Remove ``prefix`` from every key when all keys carry it (else return a copy)."""
    if state and all(k.startswith(prefix) for k in state):
        return {k[len(prefix) :]: v for k, v in state.items()}
    return dict(state)


def load_strict(model: nn.Module, path: str | Path, what: str) -> nn.Module:
    """Load ``path`` into ``model`` with strict=True and switch it to eval mode.

    A mismatch raises ValueError naming the checkpoint, the network and the first differing
    keys.
    """
    state = strip_prefix(read_state_dict(path), DATA_PARALLEL_PREFIX)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        expected = model.state_dict()
        missing = sorted(set(expected) - set(state))[:5]
        unexpected = sorted(set(state) - set(expected))[:5]
        raise ValueError(
            f"{path}: not a {what} checkpoint (missing keys {missing}, unexpected keys "
            f"{unexpected}; {str(exc).splitlines()[0]})"
        ) from exc
    flush_subnormal_(model)
    return model.eval()


def flush_subnormal_(model: nn.Module) -> int:
    """Set subnormal floats (0 < |w| < 1.18e-38) in parameters and buffers to zero, in place.

    The TwinLiteNet release has them in 62 % of one conv's weights; they change no output
    measurably but make CPU convolutions about 50 times slower. Returns how many were set.
    """
    count = 0
    with torch.no_grad():
        for tensor in [*model.parameters(), *model.buffers()]:
            if not tensor.is_floating_point():
                continue
            tiny = torch.finfo(tensor.dtype).tiny
            sub = (tensor != 0) & (tensor.abs() < tiny)
            n = int(sub.sum())
            if n:
                tensor[sub] = 0
                count += n
    return count


def load_twinlitenet(path: str | Path) -> TwinLiteNet:
    """TwinLiteNet with the weights of ``path`` (e.g. twinlitenet_bdd100k_best.pth), eval mode."""
    model = load_strict(TwinLiteNet(), path, "TwinLiteNet")
    assert isinstance(model, TwinLiteNet)
    return model


def load_espnetv2(path: str | Path, classes: int = 20) -> ESPNetv2Segmentation:
    """ESPNetv2 s=2.0 segmentation with the weights of ``path``
    (e.g. espnetv2_s2.0_cityscapes_1024x512.pth, 20 classes), eval mode."""
    model = load_strict(ESPNetv2Segmentation(classes=classes), path, "ESPNetv2 s=2.0")
    assert isinstance(model, ESPNetv2Segmentation)
    return model
