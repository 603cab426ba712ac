import sys
import numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from mcmc_coord.datasets import CONFIG_DIR
from mcmc_coord.workflows.diagnose import find_configs
from mcmc_coord.workflows.prepare import prepare
from mcmc_coord.diagnosis.measured import read_etibia
from mcmc_coord.diagnosis.effects import simulate_weights
from mcmc_coord.effects import all_groups
for cfg in find_configs("bicer2022_gc5", "all", CONFIG_DIR):
    if cfg.trial.name not in ("GC5_ss3", "GC5_ss8"):
        continue
    t, _ = prepare(cfg)
    span = t.coordinates_span
    meas = read_etibia("/work/shared/data/bicer2022_gc5/eTibia_data.mat", t.name).at_frames(t.time, span)
    s = np.ones(t.n_muscles)
    for m in all_groups(t)["knee_flexors"]:
        s[t.muscles.index(m)] = 0.3
    sim = simulate_weights(t, np.ones((1, t.n_muscles)), None, strength=s[None])
    c = {n: i for i, n in enumerate(t.coordinates)}
    ac = {n: i for i, n in enumerate(t.all_coordinates)}
    bw = t.body_weight_n
    print(t.name)
    for f in range(0, 30):
        pct = 100*(t.time[f]-span[0])/(span[1]-span[0])
        print(f"{pct:5.1f}% grf {t.grf_vertical[f,0]/bw:5.2f} knee_mom {t.id_moments[f, c['knee_angle_l']]:7.1f} ang {np.degrees(t.q[f, ac['knee_angle_l']]):5.1f} vel {np.degrees(t.qdot[f, ac['knee_angle_l']]):6.1f} hip_mom {t.id_moments[f, c['hip_flexion_l']]:6.1f} ankle {t.id_moments[f, c['ankle_angle_l']]:6.1f} | meas {meas['knee'][f]/bw:5.2f} sim {sim.loads['knee'][0,f]/bw:5.2f} | med {meas['knee_medial'][f]/bw:5.2f}/{sim.loads['knee_medial'][0,f]/bw:5.2f} lat {meas['knee_lateral'][f]/bw:5.2f}/{sim.loads['knee_lateral'][0,f]/bw:5.2f}")
