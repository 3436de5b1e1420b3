"""What a tuning returns, for either valve: :class:`TuneResult`."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._gains import write_gains
from ._optimize import plot_cost_history


class TuneResult(NamedTuple):
    """What :func:`~epvajax.tune.tune_intake` and :func:`~epvajax.tune.tune_exhaust` return.

    - `valve`: ``"intake"`` or ``"exhaust"``; `rpm`; `plant`: the plant the gains are for.
    - `settings`: the tuned settings Module (:class:`~epvajax.intake.IntakeSettings` or
      :class:`~epvajax.exhaust.ExhaustSettings`, the real-time loop's: no smoothing).
    - `values`, `hand`: the tuned values and the hand values, SI, by setting name (the
      hand values again where the tuned point did worse than them on the real-time loop).
    - `history`: the smoothed cost per evaluation (index 0 the hand settings); `wall_s`:
      the wall time after each evaluation (s); `compile_s`: the compile time (s).
    - `cost_before`, `cost_after`: the real-time (hard) loop's cost on the tuning seeds
      with the hand settings and with the returned ones.
    - `tuned_for`: the gains file's record of what the tuning used.
    """

    valve: str
    rpm: float
    plant: str
    settings: object
    values: dict
    hand: dict
    history: np.ndarray
    wall_s: np.ndarray
    compile_s: float
    cost_before: float
    cost_after: float
    tuned_for: dict

    def gains(self) -> dict:
        """The gains-file record: ``valve``, ``rpm``, ``plant``, ``settings``, ``tuned_for``."""
        return dict(valve=self.valve, rpm=self.rpm, plant=self.plant,
                    settings=dict(self.values), tuned_for=self.tuned_for)

    def write(self, path) -> dict:
        """Write the gains file (:func:`~epvajax.tune.write_gains`); returns its dict."""
        return write_gains(path, self.valve, self.rpm, self.plant, self.values,
                           self.tuned_for)

    def plot(self, ax=None):
        """The smoothed cost against iteration (:func:`~epvajax.tune.plot_cost_history`)."""
        return plot_cost_history({"gradient (Adam)": self.history}, ax=ax,
                                 title=f"{self.valve} tuning: smoothed cost")
