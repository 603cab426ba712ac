"""Every bad input is a clear error (exit 2, one line naming the key or channel) and nothing is lost.

Table-driven: each case writes a modified copy of ``configs/uhlrich2022_sub1.toml`` to tmp and
runs the CLI in-process. The cases need no OpenSim (the check comes before prepare), so they run
in the fast suite. Planted bugs each case group catches (all silent on the code before this file):

- type checks: ``samples = "100"`` crashing with a traceback, ``samples = 100.5``, ``seed = "abc"``,
  ``tolerance = inf`` accepted;
- ``ik_lowpass_hz = nan`` switching filtering off, ``body_mass_kg = -70 | nan`` running with a
  negative or NaN body weight, ``run.beta = nan`` passing the mcmc check (``beta <= 0`` is False);
- ``trial.name = "x/../../../../escaped_trial"`` writing above --out and the cache (and prepare's
  rmtree on that path); a relative data path leaving the dataset folder;
- one NaN EMG sample in the window leaving the muscle unbounded at that frame; a NaN seconds
  before the window spreading through the activation dynamics to every frame;
- an IK file given as measured loads read as the knee force; a JointReaction file with another
  name read as a curve (its first column taken as "knee").
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mcmc_coord import emg as emg_mod
from mcmc_coord.cli import main
from mcmc_coord.config import config_from_dict
from mcmc_coord.datasets import data_path, ensure_inside
from mcmc_coord.diagnosis.measured import MeasuredSpec, read_measured
from mcmc_coord.errors import ConfigError, DataFileError
from mcmc_coord.formats import read_storage, write_storage

from conftest import CONFIGS
from mcmc_coord.workflows.run import run_settings

BASE = CONFIGS / "uhlrich2022_sub1.toml"
DELETE = object()
NAN, INF = math.nan, math.inf
#: the shipped config's EMG channels, mapped to their muscles
CHANNELS = {f"{m}_activation": [m] for m in ("soleus_l", "gasmed_l", "gaslat_l", "vasmed_l", "vaslat_l",
                                              "recfem_l", "vasint_l")}


# --- writing configurations ---------------------------------------------------------------------


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def dump_toml(raw: dict) -> str:
    """Top-level scalars, then one [section] per table; nested tables and arrays inline."""
    lines = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in raw.items() if not isinstance(v, dict)]
    for section, table in raw.items():
        if isinstance(table, dict):
            lines.append(f"[{section}]")
            lines += [f"{json.dumps(k)} = {toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def modified(changes: dict) -> dict:
    """The base configuration with dotted-key changes (``DELETE`` removes a key)."""
    raw = tomllib.loads(BASE.read_text())
    for key, value in changes.items():
        *parents, last = key.split(".")
        table = raw
        for part in parents:
            table = table.setdefault(part, {}) if not part.isdigit() else table[int(part)]
        if value is DELETE:
            table.pop(last, None)
        else:
            table[last] = value
    return raw


def files_under(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.fixture
def sandbox(tmp_path, monkeypatch):
    """A tmp folder as cwd and cache; ``outside`` lists what sits beside it (nothing may appear)."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("MCMC_COORD_CACHE", str(work / "cache"))
    before = set(os.listdir(tmp_path.parent))
    yield work
    assert set(os.listdir(tmp_path.parent)) == before, "a file was written outside tmp"


def run_cli(work: Path, raw: dict, *extra: str) -> tuple[int, str]:
    cfg = work / "bad.toml"
    cfg.write_text(dump_toml(raw))
    code = main(["run", str(cfg), "--samples", "20", "--scheduler", "inline", "--out", str(work / "out"),
                 "--cache", str(work / "cache"), *extra])
    return code


def assert_clean_failure(work: Path, err: str, needle: str, only_line: bool = True) -> None:
    lines = [line for line in err.strip().splitlines() if line]
    errors = [line for line in lines if ": error: " in line]
    assert len(errors) == 1 and needle in errors[0], err
    assert not only_line or len(lines) == 1, err
    assert "Traceback" not in err
    assert not (work / "out").exists(), "a failed run must not leave a run folder"
    assert not (work / "cache").exists() or not any((work / "cache").rglob("*")), "nothing cached"


# --- the table ------------------------------------------------------------------------------------

MCMC = {"run.sampler": "mcmc"}
EFFECT = {"effects.label": "weak", "effects.strength": {"knee_crossing": 0.8}}
CASES = [
    # (id, changes, text the error line must contain)
    ("samples-string", {"run.samples": "100"}, "run.samples must be an integer, not '100'"),
    ("samples-float", {"run.samples": 100.5}, "run.samples must be an integer, not 100.5"),
    ("samples-float-20.7", {"run.samples": 20.7}, "run.samples must be an integer"),
    ("samples-bool", {"run.samples": True}, "run.samples must be an integer, not true"),
    ("start-string", {"trial.start": "0.5"}, "trial.start must be a finite number, not '0.5'"),
    ("levels-string", {"run.levels": "1,10"}, "run.levels must be a list of finite numbers"),
    ("levels-inf", {"run.levels": [1, INF]}, "run.levels[1] must be a finite number, not inf"),
    ("levels-empty", {"run.levels": []}, "run.levels must be a non-empty list"),
    ("levels-zero", {"run.levels": [1, 0]}, "run.levels[1] must be a positive weight"),
    ("levels-repeated", {"run.levels": [1, 1, 10]}, "run.levels must be distinct"),
    ("channels-list", {"emg.channels": ["soleus_l"]}, "emg.channels must be a table"),
    ("channel-empty", {"emg.channels": {**CHANNELS, "soleus_l_activation": []}}, "emg.channels.soleus_l_activation"),
    ("channel-twice", {"emg.channels": {**CHANNELS, "gasmed_l_activation": ["soleus_l"]}}, "two channels: soleus_l"),
    ("seed-string", {"run.seed": "abc"}, "run.seed must be an integer, not 'abc'"),
    ("seed-negative", {"run.seed": -1}, "run.seed must be at least 0"),
    ("lowpass-string", {"trial.ik_lowpass_hz": "six"}, "trial.ik_lowpass_hz must be a finite number, not 'six'"),
    ("lowpass-nan", {"trial.ik_lowpass_hz": NAN}, "trial.ik_lowpass_hz must be a finite number, not nan"),
    ("lowpass-negative", {"trial.ik_lowpass_hz": -6.0}, "trial.ik_lowpass_hz must be a cut-off frequency"),
    ("mass-negative", {"trial.body_mass_kg": -70.0}, "trial.body_mass_kg must be a positive mass"),
    ("mass-nan", {"trial.body_mass_kg": NAN}, "trial.body_mass_kg must be a finite number, not nan"),
    ("mass-zero", {"trial.body_mass_kg": 0}, "trial.body_mass_kg must be a positive mass"),
    ("beta-nan", {**MCMC, "run.beta": NAN}, "run.beta must be a finite number, not nan"),
    ("beta-negative", {**MCMC, "run.beta": -1.0}, "run.beta must be a positive"),
    ("chains-zero", {**MCMC, "run.chains": 0}, "run.chains must be at least 1"),
    ("thin-zero", {**MCMC, "run.thin": 0}, "run.thin must be at least 1"),
    ("burn-in-negative", {**MCMC, "run.burn_in": -1}, "run.burn_in must be at least 0"),
    ("proposal-zero", {**MCMC, "run.proposal_size": 0}, "run.proposal_size must be at least 1"),
    ("chunk-zero", {"run.chunk_size": 0}, "run.chunk_size must be at least 1"),
    ("tolerance-inf", {"emg.tolerance": INF}, "emg.tolerance must be a finite number, not inf"),
    ("tolerance-zero", {"emg.tolerance": 0.0}, "emg.tolerance must be a positive"),
    ("reserve-weight-inf", {"reserves.weight": INF}, "reserves.weight must be a finite number, not inf"),
    ("reserve-strength-zero", {"reserves.ipsilateral_strength": 0.0}, "reserves.ipsilateral_strength must be a positive"),
    ("residual-negative", {"reserves.residual_strength": -100.0}, "reserves.residual_strength must be a positive"),
    ("tendon-choice", {"model.tendon": "stiff"}, "model.tendon must be one of 'compliant', 'rigid', not 'stiff'"),
    ("initial-activation", {"model.initial_activation": 1.5}, "model.initial_activation must be an activation in (0, 1]"),
    ("grid-small", {"model.activation_grid": 4}, "model.activation_grid must be at least 8"),
    ("skip-string", {"model.skip_coordinates": "knee_angle_r_beta"}, "model.skip_coordinates must be a list of strings"),
    ("joints-numbers", {"reactions.joints": [1, 2]}, "reactions.joints[0] must be a string, not 1"),
    ("reactions-on", {"reactions.on": "both"}, "reactions.on must be one of 'child', 'parent'"),
    ("leg-choice", {"trial.leg": "left"}, "trial.leg must be one of 'l', 'r', not 'left'"),
    ("stride-zero", {"trial.frame_stride": 0}, "trial.frame_stride must be at least 1"),
    ("window-empty", {"trial.end": 10.9}, "trial window is empty"),
    ("window-reversed", {"trial.start": 12.0}, "trial window is empty: start=12.0 end=11.7"),
    ("sampler-choice", {"run.sampler": "gibbs"}, "run.sampler must be one of 'iid', 'mcmc', 'replay'"),
    ("condition-choice", {"run.condition": "emg"}, "run.condition must be one of"),
    ("target-choice", {**MCMC, "run.target": "knee_max"}, "run.target must be one of"),
    ("scale-string", {"emg.scale": {"soleus_l_activation": "2"}}, "emg.scale.soleus_l_activation must be a finite number"),
    ("scale-negative", {"emg.scale": {"soleus_l_activation": -1.0}}, "emg.scale.soleus_l_activation must be a positive"),
    ("scale-unmapped", {"emg.scale": {"nope_activation": 2.0}}, "emg.scale names channel(s) not in emg.channels: nope"),
    ("dynamics-string", {"emg.activation_dynamics": "yes"}, "emg.activation_dynamics must be true or false"),
    ("c1-unstable", {"emg.c1": 1.5}, "emg.c1 must be a coefficient in (-1, 1)"),
    ("shape-positive", {"emg.shape": 1.0}, "emg.shape must be a shape factor A in [-3, 0]"),
    ("delay-negative", {"emg.delay_s": -0.01}, "emg.delay_s must be a delay >= 0 s"),
    ("strength-zero", {**EFFECT, "effects.strength": {"knee_crossing": 0.0}}, "effects.strength.knee_crossing must be a positive"),
    ("strength-nan", {**EFFECT, "effects.strength": {"knee_crossing": NAN}}, "effects.strength.knee_crossing must be a finite number"),
    ("force-name-number", {"trial.external_forces": [{"name": 5, "applied_to_body": "calcn_r",
                                                      "force_identifier": "ground_force_v",
                                                      "point_identifier": "ground_force_p"}]},
     "trial.external_forces[0].name must be a string, not 5"),
    ("unknown-key", {"run.sampels": 3}, "unknown key(s): sampels"),
    ("unknown-section", {"solver.x": 1}, "unknown section(s): solver"),
    # names that become paths, and data paths
    ("trial-name-escape", {"trial.name": "x/../../../../escaped_trial"}, "trial.name must be a name of letters"),
    ("trial-name-dot", {"trial.name": ".hidden"}, "trial.name must be a name"),
    ("config-name-escape", {"name": "../escaped_run"}, "name must be a name of letters"),
    ("dataset-escape", {"trial.dataset": "../uhlrich2022_sub1"}, "trial.dataset must be a name"),
    ("label-escape", {**EFFECT, "effects.label": "a/../../b"}, "effects.label must be a name"),
    ("model-path-escape", {"trial.model": "../../etc/model.osim"}, "trial.model must be a path inside"),
    ("coordinates-escape", {"trial.coordinates": "../uhlrich2022_sub1/results_ik.sto"}, "trial.coordinates must be a path inside"),
    ("weight-file-escape", {"run.sampler": "replay", "run.weight_file": "../../w.csv"}, "run.weight_file must be a path inside"),
    ("emg-file-escape", {"emg.file": "../x/EMG.sto"}, "emg.file must be a path inside"),
]


def test_the_table_is_large_enough():
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("changes,needle", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_config_is_exit_2_with_one_line(changes, needle, sandbox, capsys):
    code = run_cli(sandbox, modified(changes))
    err = capsys.readouterr().err
    assert code == 2, err
    assert_clean_failure(sandbox, err, needle)
    assert files_under(sandbox) == {"bad.toml"}


@pytest.mark.parametrize("path", sorted(p for p in CONFIGS.glob("*.toml") if p.name != "datasets.toml"),
                         ids=lambda p: p.stem)
def test_every_shipped_config_still_validates(path):
    from mcmc_coord.config import load_config

    load_config(path)


def test_config_override_is_checked_like_the_file(sandbox, capsys):
    """--set goes through the same type check (a string for an int)."""
    code = run_cli(sandbox, modified({}), "--set", "run.chunk_size='ten'")
    assert code == 2
    assert_clean_failure(sandbox, capsys.readouterr().err, "run.chunk_size must be an integer, not 'ten'")


# --- containment where names become paths ---------------------------------------------------------


def test_ensure_inside_and_data_path(tmp_path):
    root = tmp_path / "cache" / "prepared"
    assert ensure_inside(root, root / "uhlrich-walk-abc") == root / "uhlrich-walk-abc"
    with pytest.raises(ConfigError, match="outside"):
        ensure_inside(root, root / "uhlrich-x/../../../../escaped-abc")
    # the parent of a '..' path is no root: containment is against the fixed folder
    with pytest.raises(ConfigError, match="outside"):
        ensure_inside(root, root / "a" / ".." / ".." / "b")
    assert data_path(tmp_path, "/abs/model.osim") == Path("/abs/model.osim")
    with pytest.raises(ConfigError, match="trial.grf must be a path inside"):
        data_path(tmp_path, "../grf.mot", "trial.grf")


def test_prepare_refuses_a_cache_folder_outside_the_cache(tmp_path):
    """Planted bug: prepare computing ``cache/prepared/<dataset>-x/../../../../<name>`` and
    writing (and rmtree-ing) there. Validation stops such a name; prepare checks again."""
    import dataclasses

    from mcmc_coord.workflows.prepare import prepare

    cfg = config_from_dict(tomllib.loads(BASE.read_text()), str(BASE))
    bad = dataclasses.replace(cfg, trial=dataclasses.replace(cfg.trial, name="x/../../../../escaped_trial"))
    cache = tmp_path / "a" / "b" / "c"
    with pytest.raises(ConfigError, match="outside"):
        prepare(bad, cache=cache)
    assert not any(tmp_path.rglob("*escaped*"))


def test_runner_refuses_a_trial_name_that_leaves_the_run_folder(tmp_path):
    from mcmc_coord.runner import execute
    from synthetic import synthetic_trial

    trial = synthetic_trial()
    trial.name = "../../escaped"
    cfg = config_from_dict({"trial": {"dataset": "none", "name": "ok", "model": "m", "coordinates": "c",
                                      "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                      "external_loads": "x.xml"}}, "synthetic")
    with pytest.raises(ConfigError, match="outside"):
        execute(run_settings(cfg), trial, np.ones((2, trial.n_muscles)), tmp_path / "a" / "run", condition="unconstrained",
                sampler_info={"name": "iid"})
    assert not any(tmp_path.rglob("*"))  # not even the run folder


# --- EMG ------------------------------------------------------------------------------------------

EMG_FILE = "EMG_allMuscles.sto"


@pytest.fixture
def emg_copy(data_dir, tmp_path):
    """write(channel, times, value) -> path of an EMG file in tmp with values planted."""
    src = read_storage(data_dir / "uhlrich2022_sub1" / EMG_FILE)

    def write(changes: list[tuple[str, float, float]], end: float | None = None) -> Path:
        data = src.data.copy()
        for channel, t, value in changes:
            data[int(np.argmin(np.abs(src.time - t))), src.labels.index(channel)] = value
        keep = src.time <= end if end is not None else np.ones(src.time.size, bool)
        path = tmp_path / "emg" / "EMG_planted.sto"
        path.parent.mkdir(exist_ok=True)
        write_storage(path, src.time[keep], src.labels, data[keep])
        return path

    write.source = src
    return write


def emg_run(sandbox, path, capsys, **changes):
    raw = modified({"emg.file": str(path), "run.condition": "emg_constrained", **changes})
    code = run_cli(sandbox, raw)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("dynamics", [False, True], ids=["plain", "activation-dynamics"])
def test_nan_emg_inside_the_window_is_named_before_opensim(emg_copy, sandbox, capsys, dynamics):
    """Planted bug: one NaN EMG sample in the window silently removing that muscle's bound."""
    path = emg_copy([("soleus_l_activation", 11.2, NAN)])
    code, err = emg_run(sandbox, path, capsys, **{"emg.activation_dynamics": dynamics})
    assert code == 2, err
    assert_clean_failure(sandbox, err, "EMG channel soleus_l_activation is nan at t=11.2000 s", only_line=False)
    assert "preparing" not in err and "frame" not in err.split("error")[0]


@pytest.mark.parametrize("changes,end,needle", [
    ([], 11.5, "not the analysed window"),
    ([("vaslat_l_activation", 11.7, NAN)], None, "vaslat_l_activation is nan at t=11.7000 s"),
    ([("gasmed_l_activation", 10.5, INF)], None, None),  # outside the window, no dynamics: harmless
], ids=["short-file", "nan-at-last-frame", "inf-outside"])
def test_other_emg_problems_before_opensim(emg_copy, sandbox, capsys, changes, end, needle):
    path = emg_copy(changes, end=end)
    raw_path = path
    if needle is None:  # harmless: the check passes (the run would go on to prepare)
        from mcmc_coord.workflows.inputs import check_inputs

        check_inputs(config_from_dict(modified({"emg.file": str(raw_path), "run.condition": "emg_constrained"}),
                                      "x.toml"), log=lambda m: None)
        return
    code, err = emg_run(sandbox, raw_path, capsys)
    assert code == 2, err
    assert_clean_failure(sandbox, err, needle, only_line=False)


def test_missing_channel_and_zero_channel_before_opensim(emg_copy, sandbox, capsys):
    path = emg_copy([])
    code, err = emg_run(sandbox, path, capsys, **{"emg.channels": {**CHANNELS, "nope_l_activation": ["soleus_r"]}})
    assert code == 2
    assert_clean_failure(sandbox, err, "EMG channel(s) nope_l_activation not in the file", only_line=False)
    src = emg_copy.source
    zero = [("recfem_l_activation", t, 0.0) for t in src.time[(src.time > 10.8) & (src.time < 11.8)]]
    code, err = emg_run(sandbox, emg_copy(zero), capsys)
    assert code == 2
    assert_clean_failure(sandbox, err, "EMG channel recfem_l_activation is zero over the whole window", only_line=False)


def _window_targets(table, dynamics):
    muscles = tuple(m for ms in CHANNELS.values() for m in ms) + ("other_l",)
    mapping = emg_mod.EMGMapping({c: tuple(ms) for c, ms in CHANNELS.items()})
    return emg_mod.emg_targets(table, mapping, muscles, np.linspace(10.9, 11.7, 41), dynamics)


def test_nan_long_before_the_window_never_reaches_it(emg_copy):
    """Planted bug: with activation dynamics a NaN six seconds before the window ran through the
    recursive filter into every frame, and tracking_bounds read the NaN as "no EMG": soleus
    unconstrained throughout. Now the filter starts after the NaN, and has settled by the window."""
    dyn = emg_mod.ActivationDynamics()
    clean = _window_targets(read_storage(emg_copy([])), dyn)
    planted = _window_targets(read_storage(emg_copy([("soleus_l_activation", 4.9, NAN)])), dyn)
    assert np.isfinite(planted.values[:, :7]).all()
    np.testing.assert_allclose(planted.values, clean.values, atol=1e-9, equal_nan=True)
    lb, ub = emg_mod.tracking_bounds(planted)
    assert (ub[:, 0] < 1).all()  # soleus bounded in every frame


def test_nan_too_close_before_the_window_with_dynamics_is_an_error(emg_copy):
    """The filter restarted after a NaN 0.1 s before the window would not have settled: refuse."""
    dyn = emg_mod.ActivationDynamics()
    table = read_storage(emg_copy([("soleus_l_activation", 10.8, NAN)]))
    with pytest.raises(DataFileError, match="soleus_l_activation is nan at t=10.8000 s, 0.100 s before"):
        _window_targets(table, dyn)
    _window_targets(table, None)  # without dynamics the NaN is outside what the window reads


def test_clean_emg_gives_the_same_targets_as_filtering_the_whole_file(emg_copy):
    """Filtering only the stretch up to the window changes nothing for a clean file."""
    table = read_storage(emg_copy([]))
    dyn = emg_mod.ActivationDynamics(c1=-0.7, c2=-0.3, shape=-1.0, delay_s=0.04)
    names = list(CHANNELS)
    whole = dyn(np.clip(table.columns(names), 0, None), table.rate_hz())
    frames = np.linspace(10.9, 11.7, 41)
    expected = np.clip(np.column_stack([np.interp(frames, table.time, whole[:, k]) for k in range(len(names))]), 0, None)
    np.testing.assert_allclose(_window_targets(table, dyn).values[:, :7], expected, rtol=0, atol=1e-12)


def test_tracking_bounds_refuse_a_partly_nan_target():
    targets = emg_mod.EMGTargets(("a_l", "b_l"), np.array([[0.2, np.nan], [np.nan, np.nan]]), {"c": ("a_l",)})
    with pytest.raises(DataFileError, match="a_l is NaN at frame 1"):
        emg_mod.tracking_bounds(targets)


# --- measured data --------------------------------------------------------------------------------


def diagnose(sandbox, measured: str) -> int:
    return main(["diagnose", "--dataset", "uhlrich2022_sub1", "--trial", "walking_baseline1", "--measured", measured,
                 "--cache", str(sandbox / "cache"), "--json", str(sandbox / "out.json")])


@pytest.mark.parametrize("name,needle", [
    ("results_ik.sto", "a kinematics (IK/coordinates) file"),
    ("results_id.sto", "an inverse-dynamics file"),
], ids=["ik", "id"])
def test_ik_or_id_file_as_measured_is_refused_before_opensim(name, needle, sandbox, capsys):
    """Planted bug: `diagnose --measured results_ik.sto` scoring pelvis_tilt (degrees) as the knee
    force and returning a confident verdict."""
    code = diagnose(sandbox, name)
    err = capsys.readouterr().err
    assert code == 2, err
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert len(errors) == 1 and needle in errors[0] and "accepted:" in errors[0], err
    assert "preparing" not in err
    assert not (sandbox / "out.json").exists() and not (sandbox / "cache").exists()


def test_joint_reaction_file_is_recognised_whatever_its_name(data_dir, tmp_path):
    """Planted bug: a JointReaction storage not named *ReactionLoads* read as a curve, its first
    column (a hip x component) taken as the knee force."""
    odd = tmp_path / "knee_from_lab.sto"
    ref = data_dir / "uhlrich2022_sub1" / "reference_so" / "results_JointReaction_JointRxn_ReactionLoads.sto"
    shutil.copy(ref, odd)
    loads = read_measured(str(odd), "walking_baseline1", {"knee": "walker_knee_l"})
    table = read_storage(ref)
    prefix = next(lab[:-3] for lab in table.labels if lab.startswith("walker_knee_l_on_") and lab.endswith("_fx"))
    expected = np.linalg.norm(table.columns([prefix + s for s in ("_fx", "_fy", "_fz")]), axis=1)
    assert set(loads.joints) == {"knee"} and loads.basis == "time"
    np.testing.assert_allclose(loads.joints["knee"], expected)


def curve(tmp_path, text: str, name: str = "curve.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_curves_name_their_joint_and_are_forces(tmp_path):
    pct = np.linspace(0, 100, 11)
    force = 800 + 1200 * np.sin(pct / 100 * np.pi)
    body = "\n".join(f"{p},{f},{f / 700}" for p, f in zip(pct, force))
    path = curve(tmp_path, "pct,F_total,F_bw\n" + body + "\n")
    with pytest.raises(ConfigError, match="needs a column named hip, knee or ankle.*F_total, F_bw|column named hip"):
        read_measured(str(path), "t", {})
    loads = read_measured(f"{path}:knee=F_total", "t", {})
    np.testing.assert_allclose(loads.joints["knee"], force)
    with pytest.raises(DataFileError, match="knee force peaks at 2.857, expected a contact force in newtons"):
        read_measured(f"{path}:knee=F_bw", "t", {})  # body weights, not N
    named = curve(tmp_path, "time,knee\n0,1000\n0.5,nan\n1,1200\n", "named.csv")
    with pytest.raises(DataFileError, match="knee force is nan at time=0.5"):
        read_measured(str(named), "t", {})
    with pytest.raises(ConfigError, match="JOINT one of hip, knee, ankle"):
        MeasuredSpec.parse(f"{path}:kne=F_total")


def test_a_mat_file_without_the_gc5_struct_is_refused(tmp_path):
    from scipy.io import savemat

    path = tmp_path / "other.mat"
    savemat(path, {"forces": np.ones((3, 3))})
    with pytest.raises(ConfigError, match="without the eTibia_data.GC5.ngait_og struct \\(variables: forces\\)"):
        read_measured(str(path), "GC5_ss1", {})


# --- corrected reruns (prepare: OpenSim, cached for the session) ----------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("changes", [{"run.samples": "4"}, {"trial.name": "x/../../escaped"},
                                     {"trial.body_mass_kg": NAN}], ids=["samples-string", "name", "mass"])
def test_corrected_rerun_succeeds_in_the_same_folder(changes, sandbox, capsys, cache_dir):
    out = sandbox / "out"
    bad = sandbox / "bad.toml"
    bad.write_text(dump_toml(modified(changes)))
    args = ["run", str(bad), "--samples", "4", "--scheduler", "inline", "--out", str(out), "--cache", str(cache_dir)]
    assert main(args) == 2 and not out.exists()
    bad.write_text(dump_toml(modified({})))  # corrected: the shipped values
    capsys.readouterr()
    assert main(args) == 0, capsys.readouterr().err
    assert len(list(out.glob("results/trial=walking_baseline1/condition=unconstrained/chunk-*.parquet"))) == 1


@pytest.mark.slow
def test_corrected_emg_rerun_succeeds_in_the_same_folder(emg_copy, sandbox, capsys, cache_dir):
    out = sandbox / "out"
    cfg = sandbox / "emg.toml"
    args = ["run", str(cfg), "--samples", "4", "--scheduler", "inline", "--out", str(out), "--cache", str(cache_dir)]
    planted = emg_copy([("soleus_l_activation", 11.2, NAN)])
    cfg.write_text(dump_toml(modified({"emg.file": str(planted), "run.condition": "emg_constrained"})))
    assert main(args) == 2 and not out.exists()
    emg_copy([])  # the same file, repaired
    capsys.readouterr()
    assert main(args) == 0, capsys.readouterr().err
    assert list(out.glob("results/trial=walking_baseline1/condition=emg_constrained/chunk-*.parquet"))
