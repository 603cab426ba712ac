"""Where peak 1 lands: `python bench/peaks.py [--strides 6]` -> bench/results/peaks.json; prints, per stride of the Uhlrich
recording, the EMG-hybrid knee and hip peak 1 by the former rule (maximum of the first half of
stance) and by ``curves.stance_peaks`` (maximum within +-10 % of stance around the first
vertical-GRF peak), as seconds after foot contact.

The strides are the ones ``mcmc-coord calibrate --strides N`` cuts (``workflows.inputs.stride_configs``);
their prepared trials come from the cache (``--cache``, default ``$MCMC_COORD_TEST_CACHE``), so
OpenSim runs only for strides not prepared yet (seconds per prepared stride). Not part of
``make bench``: a check of a definition, not a timing. docs/statistics.md renders its peak numbers
from the JSON (``docs/_gen/pages.py``: ``statistics_peaks``).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    from mcmc_coord.curves import PEAK_WINDOW, joint_for, stance_frames, stance_peaks
    from mcmc_coord.config import load_config
    from mcmc_coord.contact import joint_loads
    from mcmc_coord.workflows.inputs import emg_targets_for
    from mcmc_coord.emg_modes import run_mode
    from mcmc_coord.workflows.prepare import prepare
    from mcmc_coord.workflows.inputs import stride_configs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "uhlrich2022_sub1.toml"))
    ap.add_argument("--strides", type=int, default=6)
    ap.add_argument("--cache", default=os.environ.get("MCMC_COORD_TEST_CACHE"))
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "peaks.json")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    strides = []
    for k, c in enumerate(stride_configs(cfg, args.strides), start=1):
        trial, _ = prepare(c, cache=args.cache)
        emg = emg_targets_for(c, trial).values
        bw = joint_loads(trial, run_mode("emg_hybrid", trial, emg).actuator_forces()[:1]).in_body_weights()[0]
        grf = trial.grf_vertical[:, 0 if trial.leg == "l" else 1]
        stance = stance_frames(grf)
        on = trial.time[stance[0]]
        cells = [f"stride {k} ({c.trial.start:.2f}-{c.trial.end:.2f} s), contact {on:.2f} s"]
        record = {"stride": k, "start_s": c.trial.start, "end_s": c.trial.end, "contact_s": float(on)}
        for kind in ("knee", "hip"):
            j = trial.joints.index(joint_for(trial.joints, kind, trial.leg))
            first = stance[: stance.size // 2]
            old = int(first[np.argmax(bw[first, j])])
            pk = stance_peaks(bw[:, j], grf)
            new, g1 = int(pk["frame1"]), pk["grf_frames"][0]
            record[kind] = {"half_of_stance": {"bw": float(bw[old, j]), "t_s": float(trial.time[old])},
                            "stance_peaks": {"bw": float(bw[new, j]), "t_s": float(trial.time[new])},
                            "peak2": {"bw": float(pk["peak2"]), "t_s": float(trial.time[int(pk["frame2"])])},
                            "grf_peak1_s": float(trial.time[g1])}
            cells.append(f"{kind} peak 1: half-of-stance {bw[old, j]:.2f} BW at +{trial.time[old] - on:.2f} s, "
                         f"stance_peaks {bw[new, j]:.2f} BW at +{trial.time[new] - on:.2f} s "
                         f"(GRF peak 1 at +{trial.time[g1] - on:.2f} s)")
        print("; ".join(cells))
        strides.append(record)
    args.out.write_text(json.dumps({"command": "python bench/peaks.py", "config": Path(args.config).name,
                                    "mode": "emg_hybrid",
                                    "emg": "the file's EMG, unscaled (the peak windows are the point, not the loads)",
                                    "peak_window": PEAK_WINDOW, "strides": strides},
                                   indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
