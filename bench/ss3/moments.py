import sys
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from mcmc_coord.datasets import CONFIG_DIR
from mcmc_coord.workflows.diagnose import find_configs
from mcmc_coord.workflows.prepare import prepare
from mcmc_coord.formats import read_storage
for cfg in find_configs("bicer2022_gc5", "all", CONFIG_DIR):
    t, _ = prepare(cfg)
    span = t.coordinates_span
    pct = 100*(t.time-span[0])/(span[1]-span[0])
    sel = pct < 15
    c = {n: i for i, n in enumerate(t.coordinates)}
    k = read_storage(f"/work/shared/data/bicer2022_gc5/1_data/{t.name}_kinetics.mot")
    if cfg.trial.name == "GC5_ss1":
        print(k.labels[:12])
    print(t.name, "ankle mom max 0-15%:", round(t.id_moments[sel, c['ankle_angle_l']].max(),1), "knee min:", round(t.id_moments[sel, c['knee_angle_l']].min(),1), "subtalar?", [n for n in t.coordinates if 'subtalar' in n])
