"""Raw surface EMG to normalised linear envelopes, as the Monte Carlo knee-load seed processes it.

The seed: "band-pass filtered (30-300 Hz, 2nd order Butterworth filter, double pass), rectified
and low pass filtered (6 Hz, 2nd order Butterworth filter, double pass) to extract the linear
envelopes, which were later normalized to the maximum value identified - for each muscle - among
the available trials". ``envelope`` is that chain with scipy.signal (``butter`` + ``filtfilt``:
zero lag, the double pass squares the filter's magnitude response); ``normalise`` divides each
channel by its maximum over every given recording of the subject; an optional electromechanical
delay shifts the envelope later in time (EMG at t drives the muscle at t + delay).

Pure functions of arrays; ``processed_table`` applies them to a ``formats.Table``. Files that are
already envelopes (Uhlrich, Moco) do not come here (``[emg] processing = "processed"``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from .errors import DataFileError
from .formats import Table


@dataclass(frozen=True)
class EnvelopeSpec:
    bandpass_hz: tuple[float, float] = (30.0, 300.0)
    lowpass_hz: float = 6.0
    order: int = 2
    delay_s: float = 0.0


def envelope(raw: np.ndarray, rate_hz: float, spec: EnvelopeSpec = EnvelopeSpec()) -> np.ndarray:
    """(T, J) raw EMG -> (T, J) linear envelopes (not normalised): band-pass, full-wave
    rectification, low-pass, each filter a Butterworth of ``spec.order`` run forward and back."""
    x = np.asarray(raw, dtype=float)
    if not np.all(np.isfinite(x)):
        raise DataFileError("raw EMG holds missing samples (NaN or inf): the filters cannot run across them")
    nyquist = rate_hz / 2.0
    lo, hi = spec.bandpass_hz
    if not hi < nyquist:
        raise DataFileError(f"raw EMG sampled at {rate_hz:g} Hz cannot be band-passed up to {hi:g} Hz "
                            f"(Nyquist {nyquist:g} Hz): is it raw EMG or an envelope?")
    b, a = signal.butter(spec.order, [lo, hi], btype="bandpass", fs=rate_hz)
    band = signal.filtfilt(b, a, x - x.mean(axis=0), axis=0)
    b, a = signal.butter(spec.order, spec.lowpass_hz, btype="lowpass", fs=rate_hz)
    return signal.filtfilt(b, a, np.abs(band), axis=0)


def normalise(envelopes: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """Each channel divided by its maximum over all recordings (the subject's trials); returns
    the normalised envelopes and the (J,) maxima."""
    peak = np.max([e.max(axis=0) for e in envelopes], axis=0)
    if np.any(peak <= 0):
        raise DataFileError("a raw EMG channel has no activity in any of the subject's trials")
    return [e / peak for e in envelopes], peak


def processed_table(table: Table, channels: list[str], others: list[Table] = (),
                    spec: EnvelopeSpec = EnvelopeSpec()) -> tuple[Table, dict]:
    """``table``'s ``channels`` as normalised envelopes (other trials ``others`` of the subject
    share the normalisation), time shifted by the delay; and what was done, for the run's info."""
    envs = [envelope(t.columns(channels), t.rate_hz(), spec) for t in (table, *others)]
    normed, peak = normalise(envs)
    out = Table(table.time + spec.delay_s, tuple(channels), normed[0], source=table.source)
    info = {"route": "raw", "bandpass_hz": list(spec.bandpass_hz), "lowpass_hz": spec.lowpass_hz,
            "order": spec.order, "double_pass": True, "rectification": "full-wave",
            "electromechanical_delay_s": spec.delay_s, "normalised_over": [table.source, *(t.source for t in others)],
            "normalisation_max": {c: float(p) for c, p in zip(channels, peak)}}
    return out, info
