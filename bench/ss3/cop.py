import sys
import numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from mcmc_coord.formats import read_storage
for tr in ("ss1","ss3","ss8","ss9","ss11"):
    k = read_storage(f"/work/shared/data/bicer2022_gc5/1_data/GC5_{tr}_kinetics.mot")
    ik = read_storage(f"/work/shared/data/bicer2022_gc5/1_data/GC5_{tr}.mot")
    T0, T1 = ik.time[0], ik.time[-1]
    fy, px = k.column("1_ground_force_vy"), k.column("1_ground_force_px")
    fx = k.column("1_ground_force_vx")
    on = k.time[np.argmax(fy > 20)]
    row = []
    for p in (2, 5, 8, 11, 14, 20, 40):
        t = T0 + p/100*(T1-T0)
        i = np.argmin(abs(k.time - t))
        row.append(f"{p}%: fy {fy[i]:4.0f} fx {fx[i]:5.0f} dCOP {100*(px[i]-px[np.argmin(abs(k.time-on))+30]):5.1f}cm")
    print(tr, f"ik {T0:.3f}-{T1:.3f} on {on:.3f}", " | ".join(row))
