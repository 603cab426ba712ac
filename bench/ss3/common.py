"""What the ss3/ss11 floor scripts share: one GC5 trial's diagnosis target, and the gap metrics of
one simulated grid point against its measured knee force."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from mcmc_coord.datasets import CONFIG_DIR  # noqa: E402
from mcmc_coord.diagnosis.gap import gap_metrics  # noqa: E402
from mcmc_coord.workflows.diagnose import diagnosis_targets, find_configs  # noqa: E402


def trial_target(name: str, mc_samples: int):
    """The diagnosis target of GC5 trial ``name`` against eTibia's in-vivo knee force."""
    cfgs = [c for c in find_configs("bicer2022_gc5", "all", CONFIG_DIR) if c.trial.name == name]
    targets, _ = diagnosis_targets(cfgs, "eTibia_data.mat", mc_samples=mc_samples, log=lambda m: None)
    return targets[0]


def metrics(t, sim, g: int, kind: str = "knee") -> dict:
    """``gap_metrics`` of grid point ``g`` of ``sim`` on the scored frames where ``kind`` is measured."""
    ok = t.scored & ~np.isnan(t.loads[kind])
    return gap_metrics(sim.loads[kind][g, ok], t.loads[kind][ok], t.bw, t.pct_cycle[ok], t.grf[ok])
