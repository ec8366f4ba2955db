"""``"module:attribute"`` references: how the registries (dataloaders, pose sources, perception
providers) name implementations whose modules are imported only when used, so that optional
extras are needed only by the parts that use them."""

from __future__ import annotations

import importlib
from typing import Any


def import_reference(reference: str) -> Any:
    """The attribute a ``"module:attribute"`` reference names, importing its module; raises
    ImportError (module missing, e.g. an extra not installed) or AttributeError."""
    module_name, _, attribute = reference.partition(":")
    return getattr(importlib.import_module(module_name), attribute)
