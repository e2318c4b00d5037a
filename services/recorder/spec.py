"""The recorder's face: its configuration, what it hears on the bus, and where a recording's files are."""

from __future__ import annotations

from pathlib import Path

import msgspec

from bus_schema.messages import Role
from services.scene.spec import SceneSettings

ROLE = Role(subscribes=("**",))
SERVICE = "recorder"


class RecorderConfig(msgspec.Struct, forbid_unknown_fields=True):
    path: str
    flush_interval_s: float = 0.2
    scenario: str = ""  # the scenario flown, {"name", "table"} as JSON: written into the recording's metadata
    scene: SceneSettings | None = None  # with it, the 3-D scene too (/scene, /tf), every SCENE_EVERY_S simulated


def numbered(path: str, n: int) -> Path:
    """The n-th file of a recording: ``path`` itself, then ``<stem>.<n><suffix>`` for each restart."""
    p = Path(path)
    return p if n == 0 else p.with_name(f"{p.stem}.{n}{p.suffix}")


def next_free(path: str) -> str:
    """The first file of the recording that is not written yet."""
    n = 0
    while numbered(path, n).exists():
        n += 1
    return str(numbered(path, n))


def recording_files(path: str) -> list[str]:
    """Every file a recording (with its restarts) wrote, in the order written."""
    files: list[str] = []
    while numbered(path, len(files)).exists():
        files.append(str(numbered(path, len(files))))
    return files
