"""Checkpoints of the network in safetensors (no pickle anywhere).

A checkpoint is ``NAME.safetensors``: every tensor of the model's state dict (weights and
batch-norm statistics, bit-exact) plus, in the safetensors header metadata under key
``"uplam"``, one JSON object:

``format`` ("uplam-evidential-panoptic"), ``version`` (1), ``uplam_version``, ``classes``
(the taxonomy: name, colour, is_thing per class, in channel order), ``network`` and
``grouping`` (the config sections that rebuild the model and its instance grouping),
``image_scale``, ``normalize_mean``, ``normalize_std`` (input preprocessing), ``training``
(the full training config), ``epoch`` (completed epochs), ``global_step``, ``metrics`` (the
last validation), and ``tensors_sha256`` (SHA-256 over the tensors in sorted-key order: name,
dtype, shape, bytes), checked on load so a corrupted file is refused.

Resuming also needs ``NAME.train.safetensors``: the SGD momentum buffers
(``momentum/<parameter name>``) and the torch CPU generator state (``rng/torch``), with
metadata ``"uplam_train"``: ``epoch``, ``global_step``, the optimizer's hyperparameters and the
``tensors_sha256`` of the weights file it belongs to. The weights file alone is enough for
inference.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from uplam import __version__
from uplam._validation import as_integer
from uplam.classes import ClassTaxonomy
from uplam.config.training import InstanceGroupingConfig, NetworkConfig, TrainingConfig
from uplam.io.atomic import atomic_write_bytes
from uplam.io.files import open_regular
from uplam.perception.model import EvidentialPanopticNet

FORMAT = "uplam-evidential-panoptic"
VERSION = 1
META_KEY = "uplam"
TRAIN_META_KEY = "uplam_train"
# safetensors' own limit on its JSON header (MAX_HEADER_SIZE there)
MAX_HEADER_BYTES = 100_000_000
# the largest checkpoint opened: far above this network's (MBs to a few hundred MB); it stops
# a sparse or wrong file, the header check below stops the rest before the tensors are read
CHECKPOINT_MAX_BYTES = 64 * 2**30
_UNREADABLE = "not a readable safetensors file (corrupt or truncated?)"


class CheckpointError(ValueError):
    """A checkpoint file is missing parts, corrupt, or does not fit this version."""


@dataclass
class CheckpointMeta:
    """What a checkpoint says about its model (see the module docstring)."""

    taxonomy: ClassTaxonomy
    network: NetworkConfig
    grouping: InstanceGroupingConfig
    image_scale: float
    normalize_mean: tuple[float, float, float]
    normalize_std: tuple[float, float, float]
    training: dict[str, Any] = field(default_factory=dict)
    epoch: int = 0
    global_step: int = 0
    metrics: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_training(
        cls, taxonomy: ClassTaxonomy, config: TrainingConfig, epoch: int = 0, step: int = 0
    ) -> CheckpointMeta:
        return cls(
            taxonomy=taxonomy,
            network=config.network,
            grouping=config.grouping,
            image_scale=config.image_scale,
            normalize_mean=config.normalize_mean,
            normalize_std=config.normalize_std,
            training=config.model_dump(mode="json"),
            epoch=epoch,
            global_step=step,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "uplam_version": __version__,
            "classes": self.taxonomy.to_records(),
            "network": self.network.model_dump(mode="json"),
            "grouping": self.grouping.model_dump(mode="json"),
            "image_scale": self.image_scale,
            "normalize_mean": list(self.normalize_mean),
            "normalize_std": list(self.normalize_std),
            "training": self.training,
            "epoch": self.epoch,
            "global_step": self.global_step,
            "metrics": self.metrics,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any], source: str) -> CheckpointMeta:
        if data.get("format") != FORMAT:
            raise CheckpointError(
                f"{source}: not an uplam network checkpoint (format {data.get('format')!r})"
            )
        if data.get("version") != VERSION:
            raise CheckpointError(
                f"{source}: checkpoint version {data.get('version')!r}; this uplam reads {VERSION}"
            )
        try:
            taxonomy = ClassTaxonomy.from_records(data["classes"])
            image_scale = float(data["image_scale"])
            if not (math.isfinite(image_scale) and image_scale > 0):
                raise ValueError(f"image_scale: must be > 0, got {image_scale}")
            std = _rgb_triple(data["normalize_std"], "normalize_std")
            if not all(math.isfinite(v) and v > 0 for v in std):
                raise ValueError(f"normalize_std: every value must be > 0, got {std}")
            return cls(
                taxonomy=taxonomy,
                network=NetworkConfig.model_validate(data["network"]),
                grouping=InstanceGroupingConfig.model_validate(data["grouping"]),
                image_scale=image_scale,
                normalize_mean=_rgb_triple(data["normalize_mean"], "normalize_mean"),
                normalize_std=std,
                training=dict(data.get("training", {})),
                epoch=as_integer(data.get("epoch", 0), "epoch", minimum=0),
                global_step=as_integer(data.get("global_step", 0), "global_step", minimum=0),
                metrics=dict(data.get("metrics", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{source}: malformed checkpoint metadata ({exc})") from exc


def _rgb_triple(values: Any, name: str) -> tuple[float, float, float]:
    """Three floats (one per RGB channel), or ValueError naming the field."""
    floats = [float(v) for v in values]
    if len(floats) != 3:
        raise ValueError(f"{name}: expected 3 values (R, G, B), got {values!r}")
    return (floats[0], floats[1], floats[2])


def tensors_digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over (name, dtype, shape, raw bytes) of every tensor in sorted-key order."""
    h = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().cpu().contiguous()
        h.update(key.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _state_tensors(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}


def train_state_path(path: str | Path) -> Path:
    """``NAME.safetensors`` -> ``NAME.train.safetensors``."""
    p = Path(path)
    return p.with_name(p.name.removesuffix(".safetensors") + ".train.safetensors")


def save_checkpoint(
    path: str | Path,
    model: EvidentialPanopticNet,
    meta: CheckpointMeta,
    optimizer: torch.optim.Optimizer | None = None,
) -> Path:
    """Write the weights file (atomically) and, with ``optimizer``, the training state file."""
    path = Path(path)
    tensors = _state_tensors(model)
    digest = tensors_digest(tensors)
    header = meta.to_json()
    header["tensors_sha256"] = digest
    atomic_write_bytes(path, st_save(tensors, metadata={META_KEY: json.dumps(header)}))
    if optimizer is not None:
        names = {id(p): n for n, p in model.named_parameters()}
        state: dict[str, torch.Tensor] = {"rng/torch": torch.get_rng_state()}
        for group in optimizer.param_groups:
            for p in group["params"]:
                buf = optimizer.state.get(p, {}).get("momentum_buffer")
                if buf is not None:
                    state[f"momentum/{names[id(p)]}"] = buf.detach().cpu().contiguous().clone()
        groups = [
            {k: v for k, v in g.items() if k != "params" and isinstance(v, (int, float, bool))}
            for g in optimizer.param_groups
        ]
        train_meta = {
            "epoch": meta.epoch,
            "global_step": meta.global_step,
            "param_groups": groups,
            "weights_sha256": digest,
        }
        atomic_write_bytes(
            train_state_path(path),
            st_save(state, metadata={TRAIN_META_KEY: json.dumps(train_meta)}),
        )
    return path


def _read_header(path: Path, handle: BinaryIO, size: int) -> dict[str, Any]:
    """The JSON header of the safetensors file open as ``handle`` (``size`` bytes), read
    without the tensors: its length (the first 8 bytes) must fit the file, and the tensors it
    lists must end where the file ends."""
    prefix = handle.read(8)
    length = int.from_bytes(prefix, "little")
    if len(prefix) < 8 or length > min(size - 8, MAX_HEADER_BYTES):
        raise CheckpointError(
            f"{path}: {_UNREADABLE}: its header claims {length:,} bytes, the file holds "
            f"{size:,} (at most {MAX_HEADER_BYTES:,} are read)"
        )
    try:
        header = json.loads(handle.read(length))
    except (ValueError, RecursionError) as exc:
        # ValueError: not UTF-8, not JSON, or an integer of more digits than int() converts
        raise CheckpointError(f"{path}: {_UNREADABLE}: header is not valid JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: {_UNREADABLE}: header is not a JSON object")
    try:
        end = max(
            (
                int(entry["data_offsets"][1])
                for name, entry in header.items()
                if name != "__metadata__"
            ),
            default=0,
        )
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise CheckpointError(
            f"{path}: {_UNREADABLE}: a tensor without data_offsets ({exc!r})"
        ) from exc
    if 8 + length + end != size:
        raise CheckpointError(
            f"{path}: {_UNREADABLE}: its tensors end at byte {8 + length + end:,}, the file "
            f"holds {size:,}"
        )
    return header


def _read_safetensors(path: Path, key: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    try:
        # a regular file only (a FIFO would block, /dev/zero be read forever)
        handle = open_regular(path, CHECKPOINT_MAX_BYTES, "checkpoint", CheckpointError)
    except FileNotFoundError:
        raise FileNotFoundError(f"checkpoint not found: {path}") from None
    except IsADirectoryError:
        raise CheckpointError(f"{path}: is a folder; pass the .safetensors file") from None
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    with handle:
        size = os.fstat(handle.fileno()).st_size
        # the header first: a damaged length or a sparse file is refused after a few bytes
        header = _read_header(path, handle, size)
        handle.seek(0)
        raw = handle.read(size)
    try:
        tensors = st_load(raw)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: {_UNREADABLE}: {exc}") from exc
    text = (header.get("__metadata__") or {}).get(key)
    if text is None:
        raise CheckpointError(f"{path}: safetensors file without uplam metadata ({key!r})")
    try:
        meta = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CheckpointError(f"{path}: uplam metadata is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: uplam metadata is not a JSON object")
    return tensors, meta


def load_checkpoint(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[EvidentialPanopticNet, CheckpointMeta]:
    """Rebuild the model from a weights file; raises :class:`CheckpointError` on any mismatch.

    The model is returned in eval mode on ``device``.
    """
    path = Path(path)
    tensors, header = _read_safetensors(path, META_KEY)
    meta = CheckpointMeta.from_json(header, str(path))
    expected = header.get("tensors_sha256")
    if not isinstance(expected, str):
        raise CheckpointError(f"{path}: metadata without its tensors_sha256 checksum")
    if tensors_digest(tensors) != expected:
        raise CheckpointError(f"{path}: tensor data does not match its checksum (corrupt file)")
    # the shapes the metadata's network needs, without allocating it: a metadata field set to
    # its largest value describes a network of several GB
    with torch.device("meta"):
        skeleton = EvidentialPanopticNet(meta.taxonomy.num_classes, meta.network)
    own = skeleton.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: tensors do not fit the network its metadata describes "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    for k, v in own.items():
        if tuple(tensors[k].shape) != tuple(v.shape) or tensors[k].dtype != v.dtype:
            raise CheckpointError(
                f"{path}: tensor {k!r} is {tuple(tensors[k].shape)} {tensors[k].dtype}, the "
                f"network needs {tuple(v.shape)} {v.dtype}"
            )
    model = EvidentialPanopticNet(meta.taxonomy.num_classes, meta.network)
    model.load_state_dict(tensors, strict=True)
    model.to(device)
    model.eval()
    return model, meta


def load_training_state(
    path: str | Path,
    model: EvidentialPanopticNet,
    optimizer: torch.optim.Optimizer,
    meta: CheckpointMeta,
) -> None:
    """Restore momentum buffers, optimizer hyperparameters and the torch generator from
    ``NAME.train.safetensors`` next to the weights file ``path``."""
    state_path = train_state_path(path)
    if not state_path.exists():  # a FIFO or device is refused by the read, as what it is
        raise FileNotFoundError(
            f"cannot resume: training state {state_path} is missing (the weights file alone "
            "only serves inference)"
        )
    tensors, train_meta = _read_safetensors(state_path, TRAIN_META_KEY)
    weights_digest = tensors_digest(_state_tensors(model))
    if train_meta.get("weights_sha256") != weights_digest:
        raise CheckpointError(
            f"{state_path}: belongs to other weights than {Path(path).name} (checksum differs)"
        )
    if int(train_meta.get("epoch", -1)) != meta.epoch:
        raise CheckpointError(f"{state_path}: epoch differs from the weights file's")
    groups = train_meta.get("param_groups", [])
    if len(groups) != len(optimizer.param_groups):
        raise CheckpointError(f"{state_path}: optimizer has a different number of groups")
    for g, saved in zip(optimizer.param_groups, groups, strict=True):
        for k, v in saved.items():
            if k in g:
                g[k] = v
    device = next(model.parameters()).device
    for name, p in model.named_parameters():
        buf = tensors.get(f"momentum/{name}")
        if buf is not None:
            if buf.shape != p.shape:
                raise CheckpointError(f"{state_path}: momentum of {name!r} has a wrong shape")
            optimizer.state[p]["momentum_buffer"] = buf.to(device)
    if "rng/torch" in tensors:
        torch.set_rng_state(tensors["rng/torch"])
