"""Perception providers: where the per-camera :class:`PerceptionImage` of a frame comes from.

A provider is a callable ``provider(frame) -> {camera name: PerceptionImage}``. The command
line names one with a spec string ``kind[:argument][,kind:argument...]``, e.g. ``precomputed``
(the dataset's own perception, the default), ``checkpoint:PATH`` (an uplam network checkpoint)
or ``twinlitenet:PATH,espnetv2:PATH`` (two pretrained street networks combined). The kinds of a
spec, sorted and joined with ``+``, select the factory; the factory gets ``{kind: argument}``
and the device name. Factories are ``"module:function"`` strings imported only when used.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol

from uplam.data.frame import Frame
from uplam.data.perception_image import PerceptionImage
from uplam.references import import_reference


class PerceptionProvider(Protocol):
    def __call__(self, frame: Frame) -> Mapping[str, PerceptionImage]: ...


ProviderFactory = Callable[[dict[str, str], str], PerceptionProvider]

# "+"-joined sorted kinds -> "module:function" building the provider
PERCEPTION_PROVIDERS: dict[str, str] = {
    "precomputed": "uplam.perception.providers:precomputed_provider",
    "checkpoint": "uplam.perception.inference:checkpoint_provider",
    "espnetv2+twinlitenet": "uplam.perception.street:street_provider",
}


class PrecomputedPerception:
    """Uses ``frame.perception`` as it is (e.g. from the simulator or an offline run)."""

    def __call__(self, frame: Frame) -> Mapping[str, PerceptionImage]:
        if not frame.perception:
            raise ValueError(
                f"frame {frame.index} carries no precomputed perception; choose a network with "
                "--perception (e.g. checkpoint:PATH)"
            )
        # A camera without perception would silently lose every point only it sees.
        missing = [c for c in frame.calibration.camera_names if c not in frame.perception]
        if missing:
            raise ValueError(
                f"frame {frame.index} has no precomputed perception of camera "
                f"{', '.join(repr(c) for c in missing)} (every calibrated camera needs it)"
            )
        return frame.perception


def precomputed_provider(args: dict[str, str], device: str) -> PerceptionProvider:
    if args.get("precomputed"):
        raise ValueError("perception spec 'precomputed' takes no argument")
    return PrecomputedPerception()


def parse_perception_spec(spec: str) -> dict[str, str]:
    """``"a:x,b:y"`` -> ``{"a": "x", "b": "y"}`` (an argument may itself contain ':')."""
    parts: dict[str, str] = {}
    for item in spec.split(","):
        kind, _, arg = item.strip().partition(":")
        if not kind:
            raise ValueError(f"perception spec {spec!r}: empty kind in {item!r}")
        if kind in parts:
            raise ValueError(f"perception spec {spec!r}: kind {kind!r} given twice")
        parts[kind] = arg
    return parts


def resolve_perception(
    spec: str = "precomputed",
    device: str = "cpu",
    providers: Mapping[str, str | ProviderFactory] | None = None,
) -> PerceptionProvider:
    """Build the provider a spec names (see the module docstring)."""
    table = dict(PERCEPTION_PROVIDERS if providers is None else providers)
    parts = parse_perception_spec(spec)
    key = "+".join(sorted(parts))
    try:
        factory = table[key]
    except KeyError:
        raise ValueError(
            f"perception spec {spec!r}: unknown combination {key!r}; known: {', '.join(table)}"
        ) from None
    if isinstance(factory, str):
        try:
            factory = import_reference(factory)
        except ImportError as exc:
            raise ImportError(
                f"perception {key!r} needs an optional extra that is not installed ({exc}); "
                "try pip install 'uplam[torch]'"
            ) from exc
    return factory(parts, device)
