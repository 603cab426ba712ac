"""A run folder as one object: ``Run`` owns ``RUN/`` (layout in ``store.RunLayout``) and reads it.

As emcee's backend or arviz's InferenceData own a run's draws, ``Run`` owns what ``mcmc-coord run``
wrote: results and weights (Parquet), the trial information, the sampler's draws, the diagnostics,
and the bands and report built from them. Nothing here imports OpenSim or a scheduler, so a run
made on a cluster opens on a laptop::

    import mcmc_coord
    run = mcmc_coord.open_run("runs/uhlrich2022_sub1")
    knee = run.results(columns=["sample", "frame", "jcf_walker_knee_l_res"]).to_pandas()
    run.bands().curves["knee"]          # (samples, 101) knee resultant over stance, BW
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from .errors import ConfigError, RunError
from .store import (RunLayout, RunStatus, check_run, pick_pair, plan_key, read_manifest, read_results, read_sampler_file,
                    read_trial_info, read_weights, split_plan_key, verify_run)


@dataclass
class Run:
    """The run folder ``path`` (``open_run`` or ``mcmc_coord.run`` return one).

    ``summary`` is set when this object came from a run just made (timings, diagnostics)."""

    path: Path
    summary: object = None
    _manifest: dict | None = field(default=None, repr=False)

    def __post_init__(self):
        self.path = Path(self.path)
        if read_manifest(self.path) is None:
            raise RunError(f"{self.path} is not a run folder (no manifest.json); give the folder `mcmc-coord run` "
                           "wrote, e.g. runs/<config name>")

    @property
    def layout(self) -> RunLayout:
        return RunLayout(self.path)

    @property
    def manifest(self) -> dict:
        if self._manifest is None:
            self._manifest = read_manifest(self.path)
        return self._manifest

    @property
    def plans(self) -> list[tuple[str, str]]:
        """(trial, condition) pairs the folder holds."""
        return sorted(split_plan_key(k) for k in self.manifest.get("plans", {}))

    @property
    def trials(self) -> list[str]:
        return sorted({t for t, _ in self.plans})

    def _pick(self, trial: str | None, condition: str | None) -> tuple[str, str]:
        """The one (trial, condition) of the plans matching the arguments, or an error listing the choices."""
        return pick_pair(list(self.plans), trial, condition, self.path)

    def status(self) -> RunStatus:
        """Every chunk checked against its SHA-256; which plans are incomplete."""
        return verify_run(self.path)

    def check(self, log=None) -> RunStatus:
        """``status`` that raises ``RunError`` on a damaged or missing chunk (and logs unfinished plans)."""
        return check_run(self.path, log=log)

    def results(self, columns: list[str] | None = None, trial: str | None = None,
                condition: str | None = None) -> pa.Table:
        """Result rows (one per sample and frame); ``trial`` / ``condition`` as string columns.
        All trials and conditions unless named; ``.to_pandas()`` for a DataFrame."""
        return read_results(self.path, columns=columns, trial=trial, condition=condition)

    def weights(self, trial: str | None = None) -> pa.Table:
        """``sample, w_<muscle>`` for every sample of ``trial`` (the only one, if not named)."""
        return read_weights(self.path, trial or self._only_trial())

    def trial_info(self, trial: str | None = None) -> dict:
        """Time (s), vertical GRF per foot (N), body weight (N), muscle/coordinate/joint names."""
        return read_trial_info(self.path, trial or self._only_trial())

    def draws(self, trial: str | None = None) -> pa.Table | None:
        """Markov-chain provenance of every sample (chain, step, log target), or None for iid/replay."""
        return read_sampler_file(self.path, self.layout.draws(trial or self._only_trial()))

    def diagnostics(self, trial: str | None = None, condition: str | None = None) -> dict:
        """ESS and R-hat of the knee statistics, reserve load per frame, band width vs samples."""
        t, c = self._pick(trial, condition)
        path = self.layout.diagnostics(t, c)
        if not path.is_file():
            raise RunError(f"{path} is missing: the run of {plan_key(t, c)} did not finish; run the same command again")
        return json.loads(path.read_text())

    def bands(self, trial: str | None = None, condition: str | None = None):
        """``analysis.bands.Bands``: hip/knee/ankle curves over stance (101 points, BW), weights."""
        from .analysis.bands import load_bands

        t, c = self._pick(trial, condition)
        return load_bands(self.path, t, c)

    def summary_tables(self, trial: str | None = None, condition: str | None = None) -> dict:
        """The Monte Carlo paper's per-subject numbers (``analysis.bands.summarise``)."""
        from .analysis.bands import summarise

        return summarise(self.bands(trial, condition))

    def report(self, out: Path | None = None, log=None) -> Path:
        """Write the HTML report (default ``RUN/report.html``) and its figures; returns its path."""
        from .report.run import build

        return build(self.path, out, log=log)

    def export(self, sample="ref", fmt: str = "sto", out: Path | None = None, trial: str | None = None,
               condition: str | None = None):
        """One strategy as OpenSim/CSV/MATLAB files (``export.export_strategy``)."""
        from .export import export_strategy

        return export_strategy(self.path, sample, fmt, out or self.layout.exports, trial, condition)

    def _only_trial(self) -> str:
        if len(self.trials) != 1:
            raise ConfigError(f"{self.path} holds trials {', '.join(self.trials)}; name one")
        return self.trials[0]

    def to_dict(self) -> dict:
        status = self.status()
        return {"path": str(self.path), "plans": [plan_key(t, c) for t, c in self.plans],
                "incomplete": list(status.incomplete), "corrupt": list(status.corrupt),
                "summary": self.summary.to_dict() if hasattr(self.summary, "to_dict") else None}


def open_run(path: str | Path) -> Run:
    """The run folder at ``path`` (``RunError`` if it is not one)."""
    return Run(Path(path))
