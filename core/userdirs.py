"""The user's cache folder: `$XDG_CACHE_HOME/imloc/...` (else `~/.cache/imloc/...`), the one rule every cache uses."""

from __future__ import annotations

import os
from pathlib import Path


def user_cache(*parts: str) -> Path:
    """`$XDG_CACHE_HOME/imloc/<parts...>`, or `~/.cache/imloc/<parts...>` without the variable (not created)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base, "imloc", *parts)
