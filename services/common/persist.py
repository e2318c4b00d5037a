"""What a service keeps across its own restart: written atomically, read back or ignored with a reason.

The launcher restarts a crashed or hung service with the same configuration; what it learned or was told
must survive that. The learner writes each gains release to ``gains_path``; a restarted learner or
controller reads it back instead of learning again. The parameter store keeps its table the same way.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgspec

from bus_schema.messages import GainSet
from bus_schema.runtime import write_atomic


def read_json(path: str, kind: type) -> Any:
    """The persisted ``kind`` at ``path``, or None if there is none; ValueError (with the reason) if it is
    there but unreadable."""
    if not path or not Path(path).exists():
        return None
    try:
        return msgspec.json.decode(Path(path).read_bytes(), type=kind)
    except (OSError, msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None


def save_gains(path: str, gains: GainSet) -> None:
    write_atomic(path, msgspec.json.encode(gains))


def reload_gains(path: str) -> tuple[GainSet | None, str | None]:
    """What a restarted learner or controller finds: (the release, None), (None, why it was ignored), or (None,
    None) on a first start."""
    try:
        return read_json(path, GainSet), None
    except ValueError as exc:
        return None, f"persisted gains ignored: {exc}"
