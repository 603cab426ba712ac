"""Two sets of results, compared bit for bit: `python bench/compare_runs.py BEFORE AFTER [--out JSON]`.

BEFORE and AFTER are folders made the same way by two versions of the code, e.g. with a checkout
of each (``git worktree add``) and, in each::

    mcmc-coord run configs/uhlrich2022_sub1.toml --samples 1000 --scheduler inline --out F/uhl_iid
    mcmc-coord run configs/uhlrich2022_sub1.toml --samples 1000 --condition emg_constrained \\
        --scheduler inline --out F/uhl_iid
    mcmc-coord run configs/uhlrich2022_sub1.toml --samples 320 --sampler tempering \\
        --target knee_peak_high --scheduler inline --out F/uhl_temp
    python bench/withheld.py --models GC5_ss1,uhlrich --out F/withheld.json \\
        --cases control,knee_crossing_0.65,ankle_plantarflexors_0.50,hip_abductors_0.80,cost_exponent_3

Every Parquet file under each run folder is read and each column compared as bytes (results,
weights, sampler draws and states, EMG scales, diagnostics); for ``withheld.json`` the verdict, the
named effects, the fitted parameters, the magnitude error, the top three and the gap of every
case. The JSON says what was compared and lists any difference.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def compare_parquet(a: Path, b: Path) -> dict:
    import pyarrow.parquet as pq

    fa = sorted(p.relative_to(a).as_posix() for p in a.rglob("*.parquet"))
    fb = sorted(p.relative_to(b).as_posix() for p in b.rglob("*.parquet"))
    columns, different = 0, []
    for rel in sorted(set(fa) & set(fb)):
        ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
        if ta.schema != tb.schema:
            different.append(f"{rel}: schema")
            continue
        for name in ta.column_names:
            columns += 1
            x, y = ta[name].to_numpy(), tb[name].to_numpy()
            same = x.tobytes() == y.tobytes() if x.dtype == y.dtype and x.dtype.kind in "biuf" else np.array_equal(x, y)
            if not same:
                different.append(f"{rel}:{name}")
    return {"files": len(fa), "same_file_list": fa == fb, "columns_compared": columns,
            "columns_different": len(different), "different": different[:50]}


WITHHELD_KEYS = ("verdict", "verdict_effects", "verdict_params", "fitted_value_of_truth", "magnitude_error",
                 "family_right", "top3", "gap_before_bw")


def compare_withheld(a: Path, b: Path) -> dict:
    wa, wb = json.loads(a.read_text()), json.loads(b.read_text())
    out = {}
    for model, entry in wa["models"].items():
        after = {r["case"]: r for r in wb["models"].get(model, {}).get("rows", [])}
        for row in entry["rows"]:
            other = after.get(row["case"])
            key = f"{model}/{row['case']}"
            if other is None:
                out[key] = "missing after"
                continue
            diff = {k: [row[k], other[k]] for k in WITHHELD_KEYS if row[k] != other[k]}
            out[key] = "identical" if not diff else diff
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--out", type=Path)
    p.add_argument("--note", default="")
    args = p.parse_args(argv)
    runs = sorted(d.name for d in args.before.iterdir() if d.is_dir())
    result = {"benchmark": "compare_runs", "note": args.note,
              "runs": {r: compare_parquet(args.before / r, args.after / r) for r in runs}}
    if (args.before / "withheld.json").is_file():
        result["withheld"] = compare_withheld(args.before / "withheld.json", args.after / "withheld.json")
    result["identical"] = (all(r["same_file_list"] and not r["columns_different"] for r in result["runs"].values())
                           and all(v == "identical" for v in result.get("withheld", {}).values()))
    text = json.dumps(result, indent=1) + "\n"
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0 if result["identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
