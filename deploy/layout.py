"""The one place the deploy package asks "which observation layout does the running code
build?" — so an artefact trained for another layout is refused before it flies.

The layout registry lives in :mod:`uavbridge.observation` (``LAYOUTS: dict[str, ObsLayout]``
with ``.version``, ``.dim``, ``.table``, ``.hash``; ``DEFAULT_LAYOUT``). Until that module
exists, a provisional 21-dimensional layout (the paper's s_t ∈ R^21) stands in, so exports
and tests can be built; retarget :func:`_registry` and nothing else changes.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from dataclasses import dataclass


class UnknownLayoutError(ValueError):
    """The running code does not know this observation-layout version (one-line message)."""


@dataclass(frozen=True)
class LayoutInfo:
    """What an artefact is checked against: version name, observation width, table hash."""

    version: str
    dim: int
    hash: str


#: used only while uavbridge.observation does not exist yet
PROVISIONAL_VERSION = "provisional-21"
_PROVISIONAL_TABLE = tuple(f"s{i}" for i in range(21))


def _provisional() -> dict[str, LayoutInfo]:
    h = hashlib.sha256(json.dumps(list(_PROVISIONAL_TABLE)).encode()).hexdigest()
    return {PROVISIONAL_VERSION: LayoutInfo(PROVISIONAL_VERSION, len(_PROVISIONAL_TABLE), h)}


def _registry() -> tuple[dict[str, LayoutInfo], str]:
    """(layouts by version, default version) of the running code."""
    try:
        obs = importlib.import_module("uavbridge.observation")
    except ModuleNotFoundError as exc:
        if exc.name != "uavbridge.observation":
            raise
        return _provisional(), PROVISIONAL_VERSION
    layouts = {str(k): LayoutInfo(str(v.version), int(v.dim), str(v.hash)) for k, v in obs.LAYOUTS.items()}
    default = obs.DEFAULT_LAYOUT
    default = default if isinstance(default, str) else str(default.version)
    return layouts, default


def known_versions() -> list[str]:
    return sorted(_registry()[0])


def default_version() -> str:
    """The layout version the running code builds by default."""
    return _registry()[1]


def current_layout(version: str) -> LayoutInfo:
    """The running code's layout ``version``; :class:`UnknownLayoutError` if it has none."""
    layouts, _ = _registry()
    if version not in layouts:
        raise UnknownLayoutError(f"observation layout {version!r} is unknown to this code "
                                 f"(known: {', '.join(sorted(layouts)) or 'none'})")
    return layouts[version]


def current_layout_hash(version: str) -> str:
    """Hash of the running code's observation table for ``version`` (raises for unknown)."""
    return current_layout(version).hash
