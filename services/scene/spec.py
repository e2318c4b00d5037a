"""What the 3-D scene needs of a scenario, apart from the scene's core so that a configuration can name it
without importing foxglove-sdk."""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta


class SceneSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What the scene needs of the scenario (the launcher writes it from the scenario's sections)."""

    length_m: Annotated[float, Meta(gt=0)]  # metres per scenario length unit
    F: list[list[float]]  # 3×q: the reference position is −F v
    thrust_limit: Annotated[float, Meta(gt=0)]  # scenario length/s² per axis
    keep_out_radius: float = 0.0  # scenario length (0: none drawn)
    docking_axis: list[float] = msgspec.field(default_factory=lambda: [0.0, -1.0, 0.0])
    corridor_half_angle_deg: float = 20.0
    corridor_range: float = 0.0  # scenario length (0: none drawn)
    trail: Annotated[int, Meta(ge=2)] = 400  # positions at most on the trajectory line, spread over the flight
