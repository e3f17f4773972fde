"""The installed distribution's version: what `imloc --version` prints and what maps and manifests record."""

from __future__ import annotations


def package_version() -> str:
    """The version of the installed `imloc-edge` distribution ("unknown" from a checkout that is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("imloc-edge")
    except PackageNotFoundError:
        return "unknown"
