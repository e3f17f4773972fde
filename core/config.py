"""Config merging shared by every stage: one policy, strict everywhere.

Every `default_conf` is merged with the user's options by `merge_conf` (glue-factory style): unknown keys and
type changes are a one-line `InputError` naming the dotted key path, so a typo never silently runs a default.
"""

from __future__ import annotations

import copy
import numbers

from imloc.core.errors import InputError


def merge_conf(defaults: dict, user: dict | None, path: str = "config", open_keys: tuple[str, ...] = (),
               name: str = "") -> dict:
    """Deep-merge `user` into `defaults` (glue-factory style). Unknown keys and type changes are
    rejected with the dotted key path; sub-dicts named in `open_keys` accept any keys. `name` says whose
    options they are in the unknown-key message ("unknown covisibility option covisibility.x")."""
    out = copy.deepcopy(defaults)
    for key, value in (user or {}).items():
        where = f"{path}.{key}"
        if key not in defaults:
            whose = f"{name} " if name else ""
            raise InputError(f"unknown {whose}option {where}; known: {', '.join(sorted(defaults))}")
        default = defaults[key]
        if isinstance(default, dict) and key not in open_keys:
            if not isinstance(value, dict):
                raise InputError(f"option {where} must be a mapping, got {value!r}")
            out[key] = merge_conf(default, value, where, name=name) if default else dict(value)
        elif default is not None and value is not None and not _same_kind(default, value):
            raise InputError(f"option {where} must be {type(default).__name__}, got {value!r}")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _same_kind(default, value) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, (int, float)):
        return isinstance(value, numbers.Real)  # numpy scalars too
    if isinstance(default, (tuple, list)):  # a JSON config has no tuples
        return isinstance(value, (tuple, list))
    return isinstance(value, type(default))
