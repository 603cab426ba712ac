"""A data root (argv[1]) that is ../shared/data with GC5_ss3's plate-1 centre of pressure (px)
replaced by a straight line in time between 5 % and 14 % of the cycle (where it lags the other
trials and then jumps 7 cm): run ``MCMC_COORD_DATA=ROOT TAG=cop python candidates.py GC5_ss3``.
An experiment on the cause of ss3's first peak, not a correction of the data."""
import sys
from pathlib import Path

import numpy as np

DATA = Path("/work/shared/data")
root = Path(sys.argv[1])
root.mkdir(parents=True, exist_ok=True)
for d in DATA.iterdir():
    if d.name != "bicer2022_gc5" and not (root / d.name).exists():
        (root / d.name).symlink_to(d)
gc5 = root / "bicer2022_gc5"
(gc5 / "1_data").mkdir(parents=True, exist_ok=True)
for f in (DATA / "bicer2022_gc5").iterdir():
    if f.name != "1_data" and not (gc5 / f.name).exists():
        (gc5 / f.name).symlink_to(f)
for f in (DATA / "bicer2022_gc5" / "1_data").iterdir():
    if f.name != "GC5_ss3_kinetics.mot" and not (gc5 / "1_data" / f.name).exists():
        (gc5 / "1_data" / f.name).symlink_to(f)
src = DATA / "bicer2022_gc5" / "1_data" / "GC5_ss3_kinetics.mot"
lines = src.read_text().splitlines()
h = next(i for i, line in enumerate(lines) if line.strip() == "endheader")
labels = lines[h + 1].split("\t")
data = np.array([[float(x) for x in line.split()] for line in lines[h + 2:]])
t, cycle_s = data[:, 0], 1.075  # GC5_ss3.mot spans 0-1.075 s
ipx = labels.index("1_ground_force_px")
a, b = 0.05 * cycle_s, 0.14 * cycle_s
sel = (t > a) & (t < b)
ia, ib = np.argmin(abs(t - a)), np.argmin(abs(t - b))
data[sel, ipx] = np.interp(t[sel], [t[ia], t[ib]], [data[ia, ipx], data[ib, ipx]])
out = lines[:h + 2] + ["\t".join(f"{v:.8f}" for v in row) for row in data]
(gc5 / "1_data" / "GC5_ss3_kinetics.mot").write_text("\n".join(out) + "\n")
print(f"{gc5 / '1_data' / 'GC5_ss3_kinetics.mot'}: {int(sel.sum())} of {len(data)} rows changed")
