"""Exploration input for the learning window: u = −K0 x + η with η a sum of sinusoids (paper, remark on exploration).

Distinct tones per axis make the data persistently exciting (the rank condition). The tones and phases are
drawn once from a seed, so the same seed gives the same signal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np
from msgspec import Meta

from numerics.kron import Array


class ExplorationSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [exploration] section: the input that excites the plant while the learner gathers data."""

    amplitude: Annotated[float, Meta(gt=0, description="peak exploration input per axis (sum of sines), scenario "
                                                       "units of acceleration")]
    tones: Annotated[int, Meta(ge=1, description="sinusoids per axis, all frequencies distinct")]
    band_rad_s: Annotated[tuple[Annotated[float, Meta(ge=0)], Annotated[float, Meta(ge=0)]],
                          Meta(description="[low, high] frequency band of the tones, rad/s")]
    initial_gain: Annotated[float | list[list[float]], Meta(
        description="K0 during exploration: 0 or a 3×6 matrix; need not stabilise",
        extra={"kind": "gain", "shape": (3, 6)})]


@dataclass(frozen=True)
class ExplorationSignal:
    """η(t)_i = Σ_k a_i,k sin(ω_i,k t + φ_i,k); every axis has its own frequencies."""

    amplitudes: Array  # (m, tones) same unit as u
    frequencies: Array  # (m, tones) rad/s
    phases: Array  # (m, tones) rad

    @classmethod
    def sum_of_sines(cls, axes: int, tones: int, band: tuple[float, float], peak: float,
                     seed: int) -> ExplorationSignal:
        """``tones`` log-uniform frequencies per axis in ``band`` (rad/s), all distinct, with |η_i| ≤ ``peak``."""
        lo, hi = band
        if not (0 < lo < hi) or tones < 1 or axes < 1 or peak < 0:
            raise ValueError("exploration needs 0 < band low < band high, at least one tone and a peak ≥ 0")
        rng = np.random.default_rng(seed)
        # Stratified draw: one frequency per log-spaced slot, so no two tones of any axis coincide.
        edges = np.geomspace(lo, hi, axes * tones + 1)
        slots = rng.permutation(axes * tones).reshape(axes, tones)
        u = rng.uniform(size=(axes, tones))
        freqs = np.exp(np.log(edges[slots]) + u * (np.log(edges[slots + 1]) - np.log(edges[slots])))
        phases = rng.uniform(0.0, 2.0 * np.pi, size=(axes, tones))
        return cls(np.full((axes, tones), peak / tones), freqs, phases)

    @property
    def peak(self) -> float:
        """The bound on |η_i| over all axes: the largest sum of amplitudes."""
        return float(np.abs(self.amplitudes).sum(axis=1).max())

    def with_peak(self, peak: float) -> ExplorationSignal:
        """The same tones and phases, every amplitude scaled so that the bound is ``peak``."""
        scale = peak / self.peak if self.peak > 0 else 0.0
        return ExplorationSignal(self.amplitudes * scale, self.frequencies, self.phases)

    def __call__(self, t: float) -> Array:
        return np.sum(self.amplitudes * np.sin(self.frequencies * t + self.phases), axis=1)
