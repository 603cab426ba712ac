"""What a diagnosis scores a trial against (``TrialTarget``) and the decision rule's thresholds,
shared by the single-effect engine and the pair search (``pairs``), which both build on them."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .effects import Simulation, TrialContext

MIN_SHRINK_PCT = 30.0
NOISE_FLOOR_BW = 0.02
TIE_BW = 0.002  # BW: gaps this close are equal for the purpose of naming an effect
TIE_SUPPORT = 0.05


@dataclass
class TrialTarget:
    """What one trial is scored against: measured loads (kind -> (F,) N, NaN where missing) or EMG
    activations ((F, M), NaN for unmapped muscles), over the scored frames."""

    ctx: TrialContext
    loads: dict[str, np.ndarray] = field(default_factory=dict)
    emg: np.ndarray | None = None
    scored: np.ndarray | None = None  # (F,) bool
    pct_cycle: np.ndarray | None = None
    pct_stance: np.ndarray | None = None

    @property
    def bw(self) -> float:
        return self.ctx.trial.body_weight_n

    @property
    def grf(self) -> np.ndarray:
        """(F,) vertical GRF of the analysed foot (N): it places the peak windows."""
        return self.ctx.trial.grf_vertical[:, 0 if self.ctx.trial.leg == "l" else 1]

    def frame_errors(self, sim: Simulation) -> np.ndarray:
        """(G, F_scored) squared error per scored frame: mean over measured joints of
        ((sim - meas) / BW)^2 (EMG: mean over mapped muscles of the squared activation error)."""
        if self.emg is not None:
            mapped = ~np.isnan(self.emg[0])
            diff = sim.activations[:, self.scored][:, :, mapped] - self.emg[self.scored][:, mapped][None]
            return np.mean(diff ** 2, axis=2)
        sq = [((sim.loads[kind][:, self.scored] - meas[self.scored][None]) / self.bw) ** 2 for kind, meas in self.loads.items()]
        return np.nanmean(np.stack(sq), axis=0)

    def loss(self, sim: Simulation) -> np.ndarray:
        """(G,) gap for every simulated parameter value."""
        if self.emg is not None:
            mapped = ~np.isnan(self.emg[0])
            diff = sim.activations[:, self.scored][:, :, mapped] - self.emg[self.scored][:, mapped][None]
            return np.sqrt(np.mean(diff ** 2, axis=(1, 2)))
        out = []
        for kind, meas in self.loads.items():
            ok = self.scored & ~np.isnan(meas)
            out.append(np.sqrt(np.mean((sim.loads[kind][:, ok] - meas[ok][None]) ** 2, axis=1)) / self.bw)
        return np.mean(out, axis=0)
