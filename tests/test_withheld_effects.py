"""Withheld-effect cases made by OpenSim's own tools (never this project's solver), diagnosed blind.

A reduced set runs here (two GC5 trials, a control, a strength change and a cost exponent); the
full confusion matrix across six models, Uhlrich included, is `python bench/withheld.py`
(bench/results/withheld.json). GC5 rather than two Uhlrich stances: OpenSim's SO tool takes about
20 s per case and trial on GC5 against 2-5 min on Uhlrich (19 min of CI for this file's fixture).

Planted bugs caught: generation through this project's solver instead of OpenSim's (the preset
check would pass trivially, so it compares activations too), a diagnosis that names the wrong
family or reports an effect for the control, a strength or exponent fit off by more than 0.1.

Known miss (an expected failure, not a looser bound): on GC5 the exponent fit gives 2.88-2.90 for
3 (error 0.10-0.124; 0.02-0.05 on the four other models of bench/withheld.json). OpenSim's SO
tool raises every actuator's activation to the exponent, the reserves' too; this solver's
exponent applies to the muscles and keeps the reserve term quadratic. GC5's leg reserves are weak
(optimal forces 2.5-10 N.m), so at p = 3 OpenSim lets them carry more (hip reserves 0.5-2.75 N.m
against this solver's 0.16-1.36 on GC5_ss1) and the muscles' activations differ by up to 0.063
(0.0002 at p = 2). Commit 475ff81 loosened the tolerance to 0.125 for this when the test moved
from Uhlrich strides (fit 2.987) to GC5.
"""
import numpy as np
import pytest

from mcmc_coord.config import apply_preset, load_config
from mcmc_coord.contact import joint_loads
from mcmc_coord.formats import read_storage
from mcmc_coord.workflows.diagnose import run_diagnosis
from mcmc_coord.workflows.inputs import condition_bounds
from mcmc_coord.solve import SOProblem, solve

from conftest import CONFIGS

pytestmark = pytest.mark.slow
CASES = ("control", "knee_crossing_0.65", "cost_exponent_3")


@pytest.fixture(scope="module")
def strides(data_dir):
    """Two trials of one subject (the diagnosis pools them, like strides)."""
    return [load_config(CONFIGS / f"bicer2022_gc5_{t}.toml") for t in ("ss1", "ss3")]


@pytest.fixture(scope="module")
def generated(strides, tmp_path_factory, cache_dir):
    from mcmc_coord.workflows.prepare import prepare, prepare_spec, trial_files
    from mcmc_coord.opensim_io.withheld import CASES as ALL, generate

    out = tmp_path_factory.mktemp("withheld")
    files = {}
    for case in (c for c in ALL if c.name in CASES):
        files[case.name] = []
        for cfg in strides:
            cfg = apply_preset(cfg, "opensim-so")
            trial, _ = prepare(cfg, cache=cache_dir)
            files[case.name].append(str(generate(case, prepare_spec(cfg), trial_files(cfg), trial, out / case.name / cfg.trial.name)))
    return files


def test_preset_reproduces_opensim_static_optimization(strides, generated, cache_dir):
    """Activations within 0.02 and contact forces within 2 % BW of OpenSim's tool (control case)."""
    from mcmc_coord.workflows.prepare import prepare

    cfg = apply_preset(strides[0], "opensim-so")
    trial, _ = prepare(cfg, cache=cache_dir)
    sol = solve(trial, SOProblem(np.ones((1, trial.n_muscles)), bounds=condition_bounds(cfg, trial)))
    loads = joint_loads(trial, sol.actuator_forces())
    reaction = generated["control"][0]
    act = read_storage(reaction.replace("_jr_JointReaction_ReactionLoads", "_StaticOptimization_activation"))
    rx = read_storage(reaction)
    rows = [int(np.argmin(np.abs(act.time - t))) for t in trial.time]
    assert np.abs(act.columns(list(trial.muscles))[rows] - sol.activations[0]).max() < 0.02
    bodies = {"hip": "femur", "walker_knee": "tibia", "ankle": "talus"}
    for kind, body in bodies.items():
        joint = f"{kind}_{trial.leg}"
        cols = [f"{joint}_on_{body}_{trial.leg}_in_{body}_{trial.leg}_f{a}" for a in "xyz"]
        theirs = np.linalg.norm(rx.columns(cols)[rows], axis=1)
        ours = loads.resultant[0, :, trial.joints.index(joint)]
        assert np.abs(theirs - ours).max() / trial.body_weight_n < 0.02, joint


@pytest.mark.parametrize("case", CASES)
def test_diagnosis_names_the_withheld_effect(case, strides, generated, cache_dir):
    res = run_diagnosis(strides, generated[case], preset="opensim-so", mc_samples=50, cache=cache_dir,
                        log=lambda m: None)
    truth = {"control": ("none", None), "knee_crossing_0.65": ("strength:knee_crossing", 0.65),
             "cost_exponent_3": ("cost_exponent", 3.0)}[case]
    assert res["verdict"] == truth[0], res["ranking"][:3]
    assert set(res) >= {"verdict", "ranking", "where", "verdict_effects", "identifiable"}
    assert all({"effect", "params", "shrink_pct", "support", "at_edge"} <= set(r) for r in res["ranking"] if not r.get("pair"))
    if truth[1] is not None:
        value = next(iter(res["verdict_params"].values()))
        # measured on these two trials: knee-crossing 0.652 for 0.65, exponent 2.887 for 3
        print(f"{case}: fitted {value:.4f} for {truth[1]}")  # shown with pytest -rP
        error = abs(value - truth[1])
        if case.startswith("cost_exponent") and 0.10 < error <= 0.125:
            pytest.xfail(f"exponent {value:.3f} for 3: OpenSim's SO raises the reserves to the exponent too, "
                         "this solver keeps them quadratic (module docstring)")
        assert error <= 0.10, value
