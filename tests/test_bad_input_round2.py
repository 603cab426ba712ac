"""Bad input and faults, round two (issue 21): every case plants one defect and checks that it is
refused with a message naming the file (and row, column or setting), that nothing outside the run
folder or the cache is written, and that the CLI answers with one line and exit status 2.

No OpenSim work anywhere: time series, configurations and cohort files are checked on read or by
``workflows.inputs.check_inputs`` (before prepare); run folders come from a synthetic prepared trial.
Each test's docstring (or the parameter's name) says which planted defect it catches.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path

import matplotlib
import numpy as np
import pyarrow.parquet as pq
import pytest

from mcmc_coord.cli import main
from mcmc_coord.config import config_from_dict, load_config, parse_override
from mcmc_coord.errors import ConfigError, DataFileError, McmcCoordError, PreparedTrialError, RunError
from mcmc_coord.formats import read_storage, read_table
from mcmc_coord.lock import RunLock
from mcmc_coord.runner import execute
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles, read_weight_file
from mcmc_coord.store import read_results, read_weights
from mcmc_coord.trial import PreparedTrial

from synthetic import synthetic_trial
from test_export import six_joint_trial
from mcmc_coord.workflows.run import run_settings

matplotlib.use("Agg")

N, CHUNK = 20, 8


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def one_line_exit_2(capsys, argv) -> str:
    """Run the CLI: exit 2, one line on stderr, no traceback; returns that line."""
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# --- 1-3: every time series: strictly increasing, finite time, named file and row ----------------------


def storage_text(times, labels=("knee_angle_l", "hip_flexion_l"), in_degrees=False, values=None) -> str:
    rows = []
    for i, t in enumerate(times):
        vals = values[i] if values is not None else [0.1 * (i % 7), -0.05 * (i % 5)]
        rows.append("\t".join([repr(float(t)), *(repr(float(v)) for v in vals)]))
    head = f"test\nversion=1\nnRows={len(times)}\nnColumns={len(labels) + 1}\ninDegrees={'yes' if in_degrees else 'no'}\nendheader\n"
    return head + "\t".join(["time", *labels]) + "\n" + "\n".join(rows) + "\n"


def good_times(n=30, t0=10.8, dt=0.01):
    return [float(t) for t in np.round(t0 + dt * np.arange(n), 6)]


def reversed_block(times, first=5, last=10):
    out = list(times)
    out[first:last] = out[first:last][::-1]
    return out


def swapped(times, i=7):
    out = list(times)
    out[i], out[i + 1] = out[i + 1], out[i]
    return out


def repeated(times, i=12):
    out = list(times)
    out[i + 1] = out[i]
    return out


TIME_DEFECTS = {
    # name: (times, first bad data row (1-based), word in the message)
    "five-rows-reversed": (reversed_block(good_times()), 7, "backwards"),
    "two-rows-swapped": (swapped(good_times()), 9, "backwards"),
    "repeated-time": (repeated(good_times()), 14, "repeats"),
    "nan-time": ([*good_times()[:4], float("nan"), *good_times()[5:]], 5, "finite"),
    "inf-time": ([*good_times()[:20], float("inf"), *good_times()[21:]], 21, "finite"),
}


@pytest.mark.parametrize("suffix", [".sto", ".mot"])
@pytest.mark.parametrize("defect", sorted(TIME_DEFECTS))
def test_storage_time_axis_is_checked_on_read(defect, suffix, tmp_path):
    """Planted: a reversed/swapped/repeated/non-finite time stretch in an IK, ID or GRF storage.
    Without the check, interpolation reads moments from the wrong rows (issue 21 row 1: 233 N)."""
    times, row, word = TIME_DEFECTS[defect]
    path = tmp_path / f"inverse_dynamics{suffix}"
    path.write_text(storage_text(times))
    with pytest.raises(DataFileError) as err:
        read_storage(path)
    msg = str(err.value)
    assert str(path) in msg and f"data row {row}" in msg and word in msg
    assert f"line {row + 7}" in msg  # 6 header lines + the labels line before data row 1


def csv_text(times, column="time") -> str:
    lines = [f"{column},knee,hip"] + [f"{t!r},{0.5 + 0.01 * i},{0.2}" for i, t in enumerate(times)]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("column", ["time", "pct"])
@pytest.mark.parametrize("defect", ["two-rows-swapped", "five-rows-reversed", "repeated-time", "nan-time"])
def test_csv_time_axis_is_checked_on_read(defect, column, tmp_path):
    """Planted: a measured curve (time or percent of stance) or EMG CSV with rows out of order
    (issue 21 row 3: every gap and every effect's fit shifted)."""
    times, row, word = TIME_DEFECTS[defect]
    path = tmp_path / "measured.csv"
    path.write_text(csv_text(times, column))
    with pytest.raises(DataFileError) as err:
        read_table(path, column)
    assert str(path) in str(err.value) and f"data row {row}" in str(err.value) and word in str(err.value)


def test_emg_file_with_reversed_rows_is_refused(tmp_path):
    """Planted: issue 21 row 2, EMG rows 10.80-11.78 s reversed (soleus activation off by 0.135)."""
    from mcmc_coord.emg import read_emg

    times = good_times(100)
    path = tmp_path / "emg.sto"
    path.write_text(storage_text(reversed_block(times, 0, 99), labels=("soleus", "gasmed")))
    with pytest.raises(DataFileError, match="emg.sto: time goes backwards at data row 2"):
        read_emg(path)


@pytest.mark.parametrize("cells, where", [("0.1,abc,0.2", "column 'knee'"), ("0.1,0.2", "2 cells")])
def test_csv_text_cell_or_ragged_row_names_the_line(cells, where, tmp_path):
    """Planted: a text cell or a short row in a CSV table; the error names line and column
    (before: 'non-numeric value' without either, or a numpy traceback for a ragged row)."""
    path = tmp_path / "curve.csv"
    path.write_text("time,knee,hip\n0.0,0.5,0.2\n" + cells + "\n")
    with pytest.raises(DataFileError) as err:
        read_table(path)
    assert "line 3" in str(err.value) and where in str(err.value)


# --- inputs checked before prepare: coverage, plausibility, model file (conditions.check_inputs) -------


MODEL = ("<?xml version='1.0'?><OpenSimDocument Version='40000'><Model name='m'><JointSet><objects>"
         + "".join(f"<CustomJoint name='{j}_{s}'/>" for s in "lr" for j in ("hip", "walker_knee", "ankle"))
         + "</objects></JointSet></Model></OpenSimDocument>")


def dataset(root: Path, *, ik=None, id_=None, grf=None, model=MODEL, in_degrees=False) -> Path:
    """A small dataset folder: model, coordinates, inverse dynamics and GRF over 10.8-11.09 s."""
    d = root / "synth"
    d.mkdir(parents=True, exist_ok=True)
    (d / "model.osim").write_text(model)
    t = good_times()
    angles = [[0.3 + 0.01 * i, 0.1] for i in range(len(t))]
    (d / "ik.sto").write_text(ik if ik is not None else storage_text(t, ("knee_angle_l", "pelvis_tx"), in_degrees,
                                                                    angles))
    (d / "id.sto").write_text(id_ if id_ is not None else storage_text(t, ("knee_angle_l_moment", "hip_moment")))
    (d / "grf.mot").write_text(grf if grf is not None else storage_text(
        t, ("l_vx", "l_vy", "l_vz", "l_px", "l_py", "l_pz"), values=[[1, 600, 2, 0.1, 0, 0.2]] * len(t)))
    return root


def trial_raw(**trial) -> dict:
    base = {"dataset": "synth", "name": "synth", "model": "model.osim", "coordinates": "ik.sto",
            "inverse_dynamics": "id.sto", "grf": "grf.mot", "start": 10.85, "end": 11.0, "leg": "l",
            "external_forces": [{"name": "left", "applied_to_body": "calcn_l", "force_identifier": "l_v",
                                 "point_identifier": "l_p"}]}
    base.update(trial)
    return {"name": "synth", "trial": base}


def check(root: Path, raw=None):
    from mcmc_coord.workflows.inputs import check_inputs

    cfg = config_from_dict(raw or trial_raw(), "synth.toml")
    check_inputs(cfg, data_root=root, log=lambda msg: None)


def test_a_clean_synthetic_dataset_passes_the_checks(tmp_path):
    check(dataset(tmp_path))


INPUT_DEFECTS = {
    # name: (dataset changes, config changes, file named, words in the message)
    "id-rows-reversed": ({"id_": storage_text(reversed_block(good_times()))}, {}, "id.sto", "data row 7"),
    "grf-rows-disordered": ({"grf": storage_text(swapped(good_times(), 3), ("l_vx", "l_vy", "l_vz"),
                                                 values=[[1, 600, 2]] * 30)}, {}, "grf.mot", "data row 5"),
    "ik-repeated-time": ({"ik": storage_text(repeated(good_times(), 2))}, {}, "ik.sto", "repeats"),
    "ik-degrees-flagged-radians": ({"ik": storage_text(good_times(), ("knee_angle_l", "hip_flexion_l"),
                                                       values=[[40.0 + i, 20.0] for i in range(30)])}, {},
                                   "ik.sto", "inDegrees=no"),
    "ik-degrees-in-opensim-4-labels": ({"ik": storage_text(good_times(), ("/jointset/walker_knee_l/knee_angle_l/value",),
                                                           values=[[65.0]] * 30)}, {}, "ik.sto", "inDegrees=no"),
    "id-ends-before-window": ({"id_": storage_text(good_times(12))}, {}, "id.sto", "lies outside the data"),
    "grf-starts-after-window": ({"grf": storage_text(good_times(25, t0=10.9), ("l_vx", "l_vy", "l_vz"),
                                                     values=[[1, 600, 2]] * 25)}, {}, "grf.mot", "lies outside the data"),
    "model-truncated": ({"model": MODEL[:70]}, {}, "model.osim", "not a valid OpenSim model"),
    "model-garbage": ({"model": "\x00\x01garbage\xff"}, {}, "model.osim", "not a valid OpenSim model"),
    "model-other-xml": ({"model": "<html><body>model</body></html>"}, {}, "model.osim", "<html>"),
}


@pytest.mark.parametrize("defect", sorted(INPUT_DEFECTS))
def test_inputs_are_checked_before_prepare(defect, tmp_path):
    """Planted: each defect in one input file; before, each passed these checks and failed (or
    ran silently wrong: knee forces of 1e6 N for a degrees IK file) after a 35-86 s prepare."""
    files, trial, name, words = INPUT_DEFECTS[defect]
    root = dataset(tmp_path, **files)
    with pytest.raises(DataFileError) as err:
        check(root, trial_raw(**trial))
    assert name in str(err.value) and words in str(err.value), str(err.value)


@pytest.mark.parametrize("joints, words", [
    (["hip_l", "ankle_l"], "one knee joint of the analysed leg 'l'"),
    (["hip_l", "walker_knee_r"], "one knee joint of the analysed leg 'l'"),
    (["hip_l", "walker_kne_l"], "unknown joint(s): walker_kne_l"),
])
def test_reaction_joints_are_checked_against_the_model_before_prepare(joints, words, tmp_path):
    """Planted: reactions.joints naming no knee of the analysed leg (or a misspelt one): accepted,
    then failing after a 35-86 s prepare with half a run folder written."""
    root = dataset(tmp_path)
    raw = trial_raw()
    raw["reactions"] = {"joints": joints}
    with pytest.raises(ConfigError) as err:
        check(root, raw)
    assert words in str(err.value)


def test_grf_named_by_an_external_loads_file_is_checked(tmp_path):
    """Planted: disordered rows in the GRF file that the ExternalLoads XML names (no trial.grf)."""
    root = dataset(tmp_path, grf=storage_text(swapped(good_times(), 10), ("l_vx", "l_vy", "l_vz"),
                                              values=[[1, 600, 2]] * 30))
    (root / "synth" / "loads.xml").write_text(
        "<OpenSimDocument Version='40000'><ExternalLoads name='x'><objects/><datafile>grf.mot</datafile>"
        "</ExternalLoads></OpenSimDocument>")
    raw = trial_raw(grf="", external_loads="loads.xml")
    del raw["trial"]["external_forces"]
    with pytest.raises(DataFileError, match="grf.mot: time goes backwards at data row 12"):
        check(root, raw)


# --- configuration values that fail late today ---------------------------------------------------------


def synthetic_raw(**sections) -> dict:
    raw = {"name": "synthetic", "trial": {"dataset": "none", "name": "synthetic", "model": "m", "coordinates": "c",
                                          "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                          "external_loads": "x.xml"},
           "run": {"chunk_size": CHUNK}}
    for name, values in sections.items():
        raw[name] = {**raw.get(name, {}), **values}
    return raw


BAD_VALUES = {
    "joints-listed-twice": ({"reactions": {"joints": ["hip_l", "walker_knee_l", "walker_knee_l"]}}, "more than once"),
    "levels-1e-300": ({"run": {"levels": [1.0, 1e-300]}}, "run.levels[1]"),
    "levels-1e300": ({"run": {"levels": [1.0, 1e300]}}, "run.levels[1]"),
    "reserve-strength-1e308": ({"reserves": {"ipsilateral_strength": 1e308}}, "reserves.ipsilateral_strength"),
    "reserve-weight-1e-300": ({"reserves": {"weight": 1e-300}}, "reserves.weight"),
    "effect-strength-1e308": ({"effects": {"label": "x", "strength": {"knee_crossing": 1e308}}}, "effects.strength"),
    "calibrated-strength-1e308": ({"calibrated": {"strength": {"m0_l": 1e308}}}, "calibrated.strength"),
    "samples-1e11": ({"run": {"samples": 100_000_000_000}}, "run.samples"),
    "chunk-size-1e9": ({"run": {"chunk_size": 1_000_000_000}}, "run.chunk_size"),
    "contact-alpha-1e308": ({"objective": {"contact": {"alpha": 1e308}}}, "objective.contact.alpha"),
    "beta-1e300": ({"run": {"sampler": "mcmc", "beta": 1e300}}, "run.beta"),
}


@pytest.mark.parametrize("case", sorted(BAD_VALUES))
def test_values_the_solver_cannot_take_are_refused_before_any_work(case):
    """Planted: values that pass "positive" but overflow or make the problem singular (a solver
    traceback after prepare), a sample count that runs out of memory, joint lists that fail after
    prepare (issue 21, weak: "accepted, then failing late")."""
    sections, key = BAD_VALUES[case]
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        config_from_dict(synthetic_raw(**sections), "bad.toml")


@pytest.mark.parametrize("text", ["run.=5", "..=5", ".samples=5", "run..samples=5"])
def test_set_with_an_empty_key_part_is_named(text):
    """Planted: --set run.=5 used to name an empty key deep inside validation."""
    with pytest.raises(ConfigError, match="empty part"):
        parse_override(text)


def test_config_that_is_not_utf8_is_one_config_error(tmp_path):
    """Planted: a Latin-1 config file (before: a UnicodeDecodeError traceback)."""
    path = tmp_path / "latin.toml"
    path.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(path)


# --- cohort files --------------------------------------------------------------------------------------


COHORT_DEFECTS = {
    "group-as-string": ('[groups]\nA = "kainz2024_TD01"\nB = ["kainz2024_PA01"]\n', "list of configuration names"),
    "member-in-two-groups": ('[groups]\nA = ["kainz2024_TD01"]\nB = ["kainz2024_TD01"]\n', "groups A and B"),
    "member-twice-in-a-group": ('[groups]\nA = ["kainz2024_TD01", "kainz2024_TD01"]\nB = ["x"]\n', "twice"),
    "member-escaping-configs": ('[groups]\nA = ["../../../../tmp/x/cfg"]\nB = ["y"]\n', "member"),
    "member-absolute-path": ('[groups]\nA = ["/tmp/x/cfg"]\nB = ["y"]\n', "member"),
    "group-name-with-slash": ('[groups]\n"A/../../x" = ["a"]\nB = ["y"]\n', "group name"),
    "groups-not-a-table": ('groups = "A"\n', "[groups] must be a table"),
    "invalid-toml": ('[groups\nA = ["a"]\n', "invalid TOML"),
}


@pytest.mark.parametrize("defect", sorted(COHORT_DEFECTS))
def test_cohort_file_defects_are_one_config_error(defect, tmp_path):
    """Planted: issue 21 row 10 (a member named ../../../../tmp/x/cfg read its config from outside
    --configs and wrote its run outside runs/), and the weak cohort cases."""
    from mcmc_coord.analysis.cohorts import load_cohort

    text, words = COHORT_DEFECTS[defect]
    path = tmp_path / "c.toml"
    path.write_text('name = "c"\n' + text)
    with pytest.raises(ConfigError) as err:
        load_cohort(path)
    assert words in str(err.value)


def test_cohort_file_not_utf8_is_one_line_exit_2(tmp_path, capsys):
    """Planted: a cohort file in Latin-1 (before: a UnicodeDecodeError traceback)."""
    path = tmp_path / "c.toml"
    path.write_bytes('name = "\xe9"\n[groups]\nA = ["a"]\nB = ["b"]\n'.encode("latin-1"))
    err = one_line_exit_2(capsys, ["cohort", str(path), "--out", str(tmp_path / "out")])
    assert "not UTF-8" in err
    assert not (tmp_path / "out").exists()


# --- weight files --------------------------------------------------------------------------------------


WEIGHT_DEFECTS = {
    "text-cell.csv": ("w_m0_l,w_m1_l\n1,10\n1,ten\n", "line 3, column 'w_m1_l'"),
    "ragged-row.csv": ("w_m0_l,w_m1_l\n1,10\n1\n", "line 3 has 1 cells"),
    "no-rows.csv": ("w_m0_l,w_m1_l\n", "no weight rows"),
    "empty.csv": ("", "empty weight file"),
    "zero-weight.csv": ("w_m0_l,w_m1_l\n1,0\n", "column 'm1_l'"),
    "broken.parquet": (b"PAR1 this is not parquet", "not a readable Parquet file"),
}


@pytest.mark.parametrize("name", sorted(WEIGHT_DEFECTS))
def test_weight_file_defects_name_the_column_and_problem(name, tmp_path):
    """Planted: text cells, ragged rows, no rows, a zero weight, a broken Parquet file (before:
    tracebacks, or errors naming neither column nor problem)."""
    content, words = WEIGHT_DEFECTS[name]
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(DataFileError) as err:
        read_weight_file(path)
    assert str(path) in str(err.value) and words in str(err.value), str(err.value)


def test_parquet_weights_with_text_column_are_named(tmp_path):
    import pyarrow as pa

    path = tmp_path / "w.parquet"
    pq.write_table(pa.table({"w_m0_l": [1.0, 10.0], "w_m1_l": ["1", "x"]}), path)
    with pytest.raises(DataFileError, match="column 'w_m1_l' holds string"):
        read_weight_file(path)


# --- command line: empty paths, zero workers, usage errors, empty cache variable ----------------------


def write_synthetic_config(tmp_path) -> Path:
    path = tmp_path / "synthetic.toml"
    path.write_text('name = "synthetic"\n[trial]\ndataset = "none"\nname = "synthetic"\nmodel = "m"\n'
                    'coordinates = "c"\ninverse_dynamics = "i"\ngrf = "g"\nstart = 0.0\nend = 1.0\nleg = "l"\n'
                    'external_loads = "x.xml"\n')
    return path


def test_out_empty_is_refused_and_nothing_is_written(tmp_path, capsys, monkeypatch):
    """Planted: issue 21 row 5, --out '' (an unset shell variable) wrote the run into the cwd."""
    monkeypatch.chdir(tmp_path)
    cfg = write_synthetic_config(tmp_path)
    err = one_line_exit_2(capsys, ["run", str(cfg), "--out", "", "--scheduler", "inline"])
    assert "empty" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synthetic.toml"]


def test_api_run_with_an_empty_out_is_refused(tmp_path, monkeypatch):
    import mcmc_coord

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="empty"):
        mcmc_coord.run(write_synthetic_config(tmp_path), "")


def test_workers_zero_is_refused(tmp_path, capsys):
    """Planted: --workers 0 started the default 2 workers."""
    err = one_line_exit_2(capsys, ["run", str(write_synthetic_config(tmp_path)), "--workers", "0",
                                   "--out", str(tmp_path / "r")])
    assert "--workers" in err
    assert not (tmp_path / "r").exists()


def test_set_with_empty_key_is_one_line(tmp_path, capsys):
    err = one_line_exit_2(capsys, ["run", str(write_synthetic_config(tmp_path)), "--set", "run.=5",
                                   "--out", str(tmp_path / "r")])
    assert "empty part" in err


def test_samples_1e11_is_one_line_naming_the_setting(tmp_path, capsys):
    """Planted: --samples 100000000000 ran out of memory with a traceback."""
    err = one_line_exit_2(capsys, ["run", str(write_synthetic_config(tmp_path)), "--samples", "100000000000",
                                   "--out", str(tmp_path / "r")])
    assert "run.samples" in err


def test_usage_errors_are_one_line(tmp_path, capsys):
    """Planted: argparse's usage block (many lines) for a mistyped number."""
    err = one_line_exit_2(capsys, ["run", str(write_synthetic_config(tmp_path)), "--samples", "1e11"])
    assert "--samples" in err


def test_empty_cache_variable_is_refused(monkeypatch, tmp_path):
    """Planted: MCMC_COORD_CACHE= (set, empty) wrote the cache to ./prepared."""
    pytest.importorskip("opensim")
    from mcmc_coord.opensim_io.cache import cache_root

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MCMC_COORD_CACHE", "")
    with pytest.raises(ConfigError, match="MCMC_COORD_CACHE"):
        cache_root()


@pytest.mark.parametrize("value", ["", "  "])
def test_empty_data_variable_is_refused_like_the_cache_one(monkeypatch, tmp_path, capsys, value):
    """``MCMC_COORD_DATA`` set but empty is one line, exit 2, in every place that reads it (data
    root, roots looked at, fetch folder). Planted bug: an empty value silently ignored (data was
    then looked for, and fetched, elsewhere), or one of the three readers still reading it itself."""
    from mcmc_coord import datasets

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MCMC_COORD_DATA", value)
    for read in (datasets.data_root, datasets.candidate_roots, datasets.default_fetch_root):
        with pytest.raises(ConfigError, match="MCMC_COORD_DATA is set but empty"):
            read()
    assert "MCMC_COORD_DATA is set but empty" in one_line_exit_2(capsys, ["data", "where"])
    assert not any(tmp_path.iterdir())


# --- run folders: the format marker, only the manifest's chunks, verified ------------------------------


def weights_for(trial, n=N, seed=0):
    sampled = leg_muscles(trial.muscles, trial.leg)
    return expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=seed).draw(n))


def make_run(out: Path, trial=None, seed=0, n=N):
    trial = trial or synthetic_trial()
    raw = synthetic_raw(run={"seed": seed})
    return execute(run_settings(config_from_dict(raw, "synthetic")), trial, weights_for(trial, n, seed), out,
                   condition="unconstrained", sampler_info={"name": "iid", "seed": seed})


def run_six(out: Path):
    """A complete 20-sample run of a trial with hip, knee and ankle joints (bands and exports
    work); the same call on the same folder resumes it."""
    trial = six_joint_trial()
    return execute(run_settings(config_from_dict(synthetic_raw(), "synthetic")), trial, weights_for(trial), out,
                   condition="unconstrained", sampler_info={"name": "iid"})


@pytest.fixture(scope="module")
def six_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("six") / "run"
    run_six(out)
    return out


@pytest.fixture
def run_copy(six_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(six_run, out)
    return out


FOREIGN = {"config": {"tool": "other"}, "versions": {"other": "1.0"}, "updated": "2020-01-01"}


def test_another_tools_manifest_is_refused_and_left_untouched(tmp_path):
    """Planted: issue 21 row 4, --out at a folder holding another tool's manifest.json: its config,
    versions and updated values were overwritten."""
    (tmp_path / "manifest.json").write_text(json.dumps(FOREIGN))
    before = digest(tmp_path / "manifest.json")
    with pytest.raises(RunError, match="not an mcmc_coord run folder"):
        make_run(tmp_path)
    assert digest(tmp_path / "manifest.json") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


@pytest.mark.parametrize("reader", ["open_run", "report", "export", "read_results"])
def test_readers_refuse_a_foreign_manifest(reader, tmp_path):
    """Planted: a folder with another tool's manifest.json opened as a run folder."""
    (tmp_path / "manifest.json").write_text(json.dumps({**FOREIGN, "plans": {}, "chunks": {}}))
    with pytest.raises(McmcCoordError, match="not an mcmc_coord run folder"):
        if reader == "open_run":
            import mcmc_coord

            mcmc_coord.open_run(tmp_path)
        elif reader == "report":
            from mcmc_coord.report.run import build

            build(tmp_path)
        elif reader == "export":
            from mcmc_coord.export import export_strategy

            export_strategy(tmp_path, "ref", "csv", tmp_path / "x")
        else:
            read_results(tmp_path)
    assert not (tmp_path / "report.html").exists()


def test_a_newer_format_version_is_refused(run_copy):
    manifest = json.loads((run_copy / "manifest.json").read_text())
    manifest["format"]["version"] = 99
    (run_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(RunError, match="format version 99"):
        read_results(run_copy)


def test_a_folder_of_other_files_is_refused_and_left_untouched(tmp_path):
    """Planted: --out at a folder of the user's own files (no manifest): the run wrote beside them."""
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match="no run manifest.json"):
        make_run(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_stale_chunks_of_a_deleted_manifest_are_never_mixed(tmp_path):
    """Planted: issue 21 row 8, manifest deleted and a new run started into the folder: report
    mixed 10 new samples with 10 old ones."""
    make_run(tmp_path, seed=1)
    (tmp_path / "manifest.json").unlink()
    stale = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.parquet"))
    with pytest.raises(RunError, match="no run manifest.json"):
        make_run(tmp_path, seed=2, n=10)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.parquet")) == stale


def foreign_chunk(run: Path, tmp_path: Path) -> Path:
    """A valid chunk of another run (other seed, 24 samples) copied in as chunk-00005."""
    other = tmp_path / "other"
    trial = six_joint_trial()
    execute(run_settings(config_from_dict(synthetic_raw(run={"seed": 7, "chunk_size": 24}), "synthetic")), trial,
            weights_for(trial, 24, seed=7), other, condition="unconstrained", sampler_info={"name": "iid"})
    src = next((other / "results").rglob("chunk-00000.parquet"))
    dst = next((run / "results").rglob("chunk-00000.parquet")).with_name("chunk-00005.parquet")
    shutil.copy(src, dst)
    wsrc = next((other / "weights").rglob("chunk-00000.parquet"))
    shutil.copy(wsrc, next((run / "weights").rglob("chunk-00000.parquet")).with_name("chunk-00005.parquet"))
    return dst


def test_a_foreign_chunk_is_not_read(run_copy, tmp_path):
    """Planted: issue 21 row 6, a valid chunk of another run copied into a complete run folder:
    report counted 45 samples of a 20-sample run."""
    foreign_chunk(run_copy, tmp_path)
    frames = six_joint_trial().n_frames
    assert read_results(run_copy).num_rows == N * frames
    assert read_weights(run_copy).num_rows == N


def test_a_foreign_chunk_is_not_in_the_bands(run_copy, tmp_path):
    from mcmc_coord.analysis.bands import load_bands

    foreign_chunk(run_copy, tmp_path)
    assert load_bands(run_copy, "synthetic", "unconstrained").samples.size == N


def test_a_sample_of_a_foreign_chunk_is_not_exported(run_copy, tmp_path):
    """Planted: issue 21 row 7, export of a sample that only the foreign chunk holds."""
    from mcmc_coord.export import export_strategy

    foreign_chunk(run_copy, tmp_path)
    with pytest.raises(ConfigError, match="sample 22 is not in"):
        export_strategy(run_copy, 22, "csv", tmp_path / "x")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("field, value", [("trial", "../../evil"), ("condition", "../x")])
def test_manifest_names_that_would_leave_the_folder_are_refused(field, value, run_copy, tmp_path):
    """Planted: a chunk record whose trial or condition climbs out of the run folder (its chunk
    path and the export's file names are built from it)."""
    manifest = json.loads((run_copy / "manifest.json").read_text())
    for rec in manifest["chunks"].values():
        rec[field] = value
    (run_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(RunError, match="chunk record"):
        read_results(run_copy)


def flip(path: Path, at: int | None = None) -> None:
    data = bytearray(path.read_bytes())
    for k in range(4):  # four bytes, as the probe did
        data[(at or len(data) // 2) + k] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("reader", ["export", "read_results", "run.results", "bands", "read_weights"])
def test_every_reader_verifies_the_chunks(reader, run_copy, tmp_path):
    """Planted: issue 21 row 9, four bytes flipped in a chunk: export wrote garbage values with
    exit 0 (report refused the same folder)."""
    part = "weights" if reader == "read_weights" else "results"
    chunk = next((run_copy / part).rglob("chunk-00001.parquet"))
    flip(chunk)
    with pytest.raises(RunError, match="chunk-00001"):
        if reader == "export":
            from mcmc_coord.export import export_strategy

            export_strategy(run_copy, 9, "csv", tmp_path / "x")
        elif reader == "read_results":
            read_results(run_copy)
        elif reader == "run.results":
            import mcmc_coord

            mcmc_coord.open_run(run_copy).results()
        elif reader == "bands":
            from mcmc_coord.analysis.bands import load_bands

            load_bands(run_copy, "synthetic", "unconstrained")
        else:
            read_weights(run_copy)
    assert not (tmp_path / "x").exists()


def test_cli_export_of_a_damaged_chunk_is_one_line_exit_2(run_copy, tmp_path, capsys):
    flip(next((run_copy / "results").rglob("chunk-00002.parquet")))
    err = one_line_exit_2(capsys, ["export", str(run_copy), "--sample", "ref", "--format", "csv",
                                   "--out", str(tmp_path / "x")])
    assert "chunk-00002" in err


@pytest.mark.parametrize("change", ["body-weight-zero", "body-weight-changed", "names-changed"])
def test_trial_information_is_inside_the_hashes(change, run_copy, tmp_path):
    """Planted: a run's trials/<trial>.json edited (body weight 0 gave NaN or inf in reports and
    exports; another body weight scaled every BW number silently)."""
    from mcmc_coord.analysis.bands import load_bands
    from mcmc_coord.export import export_strategy

    path = run_copy / "trials" / "synthetic.json"
    info = json.loads(path.read_text())
    if change == "body-weight-zero":
        info["body_weight_n"] = 0.0
    elif change == "body-weight-changed":
        info["body_weight_n"] *= 0.9
    else:
        info["muscles"] = list(reversed(info["muscles"]))
    path.write_text(json.dumps(info))
    with pytest.raises(RunError, match="synthetic.json"):
        load_bands(run_copy, "synthetic", "unconstrained")
    with pytest.raises(RunError, match="synthetic.json"):
        export_strategy(run_copy, "ref", "csv", tmp_path / "x")


# --- the prepared-trial cache: the whole entry is covered -----------------------------------------------


@pytest.mark.parametrize("change", ["body-weight-843-to-743", "muscle-renamed", "leg-changed"])
def test_a_changed_cache_trial_json_is_an_unusable_entry(change, tmp_path):
    """Planted: issue 21 row 13, one byte of a cached trial.json changed (body weight 843.76 ->
    743.76 N): used silently, knee peak +13 %."""
    trial = dataclasses.replace(synthetic_trial(), body_weight_n=843.76)
    trial.save(tmp_path / "t")
    path = tmp_path / "t" / "trial.json"
    text = path.read_text()
    edits = {"body-weight-843-to-743": ("843.76", "743.76"), "muscle-renamed": ('"m0_l"', '"m9_l"'),
             "leg-changed": ('"leg": "l"', '"leg": "r"')}
    old, new = edits[change]
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(PreparedTrialError, match="damaged"):
        PreparedTrial.load(tmp_path / "t")


# --- no symbolic link inside a run folder is followed -------------------------------------------------


def test_a_lock_symlink_does_not_truncate_its_target(tmp_path):
    """Planted: issue 21 row 14, RUN/.lock a symlink to a file elsewhere: that file was truncated."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").symlink_to(victim)
    with pytest.raises(RunError, match="symbolic link"), RunLock(run):
        pass
    assert victim.read_text() == "precious"


@pytest.mark.parametrize("link", ["results", "trials", "manifest.json"])
def test_a_linked_folder_or_file_inside_a_run_is_refused(link, run_copy, tmp_path):
    """Planted: a results/ or trials/ folder (or the manifest) linked to another place: a resumed
    run wrote its files there."""
    elsewhere = tmp_path / "elsewhere"
    shutil.move(run_copy / link, elsewhere)
    (run_copy / link).symlink_to(elsewhere)
    (run_copy / "results" / "trial=synthetic" / "condition=unconstrained" / "chunk-00001.parquet").unlink(
        missing_ok=True)  # a resume then writes a chunk (through the link, were it followed)
    before = {p: digest(p) for p in ([elsewhere] if elsewhere.is_file() else elsewhere.rglob("*")) if p.is_file()}
    with pytest.raises(RunError, match="symbolic link"):
        run_six(run_copy)
    assert {p: digest(p) for p in before} == before


def test_a_link_at_a_temporary_name_is_not_written_through(tmp_path):
    """Planted: a symlink at the chunk's predictable temporary name: the chunk was written through
    it into the file it points to."""
    from mcmc_coord.store import write_atomic
    import pyarrow as pa

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    target = tmp_path / "run" / "results" / "chunk-00000.parquet"
    target.parent.mkdir(parents=True)
    (target.parent / f".{target.name}.{os.getpid()}.tmp").symlink_to(victim)
    write_atomic(pa.table({"a": [1, 2]}), target)
    assert victim.read_text() == "precious"
    assert pq.read_table(target).num_rows == 2


# --- figures and report files are written whole or not at all ------------------------------------------


def test_a_full_disk_leaves_the_previous_figure_intact(tmp_path, monkeypatch):
    """Planted: a figure written in place: a full disk left a truncated SVG beside complete ones."""
    import errno

    import matplotlib.pyplot as plt

    from mcmc_coord.figures import to_files

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    (first,) = to_files(fig, tmp_path / "fig", formats=("svg",))
    before = first.read_bytes()
    real = fig.savefig

    def full_disk(path, **kw):
        real(path, **kw)
        with open(path, "r+b") as fh:  # half written, then the disk is full
            fh.truncate(100)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fig, "savefig", full_disk)
    with pytest.raises(OSError):
        to_files(fig, tmp_path / "fig", formats=("svg",))
    plt.close(fig)
    assert first.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.svg"]


def test_a_failed_csv_export_leaves_no_partial_file(tmp_path, monkeypatch):
    """Planted: an export CSV written in place: a failure mid-write left half a table."""
    import csv

    from mcmc_coord.export import ExportTable, write_csv

    table = ExportTable("force", ("a", "b"), np.ones((3, 2)), np.arange(3.0))
    path = write_csv(tmp_path / "t.csv", table, ("time", np.arange(3.0)))
    before = path.read_bytes()

    class Broken:
        def __init__(self, fh):
            self.fh = fh

        def writerow(self, row):
            self.fh.write("partial,")

        def writerows(self, rows):
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(csv, "writer", Broken)
    with pytest.raises(OSError):
        write_csv(tmp_path / "t.csv", table, ("time", np.arange(3.0)))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]


@pytest.mark.parametrize("model", ["truncated", "garbage"])
def test_prepare_names_a_bad_model_file_before_opensim_reads_it(model, tmp_path, capsys, monkeypatch):
    """Planted: a truncated or garbage .osim given to `mcmc-coord prepare` (before: OpenSim's own
    exception as a traceback, after the inputs were hashed)."""
    pytest.importorskip("opensim")
    text = MODEL[:70] if model == "truncated" else "\x00\x01garbage"
    root = dataset(tmp_path / "data", model=text)
    monkeypatch.setenv("MCMC_COORD_DATA", str(root))
    cfg = tmp_path / "synth.toml"
    cfg.write_text('name = "synth"\n[trial]\ndataset = "synth"\nname = "synth"\nmodel = "model.osim"\n'
                   'coordinates = "ik.sto"\ninverse_dynamics = "id.sto"\ngrf = "grf.mot"\nstart = 10.85\n'
                   'end = 11.0\nleg = "l"\n[[trial.external_forces]]\nname = "left"\napplied_to_body = "calcn_l"\n'
                   'force_identifier = "l_v"\npoint_identifier = "l_p"\n')
    err = one_line_exit_2(capsys, ["prepare", str(cfg), "--cache", str(tmp_path / "cache")])
    assert "model.osim: not a valid OpenSim model file" in err
    assert not list((tmp_path / "cache").rglob("*.npz"))


def test_a_report_of_conditions_with_different_sample_counts_is_written(tmp_path):
    """A folder holding 24 unconstrained and 16 EMG-constrained solutions of one trial (the
    second condition run with fewer samples: they share the first 16 weight vectors) gets its
    report, and each condition's edges come from its own samples. Planted bug (the old code): the
    trial's 24 weight vectors matched against the 16 values, an IndexError traceback."""
    import json

    from mcmc_coord.report.run import build

    trial = six_joint_trial()
    settings = run_settings(config_from_dict(synthetic_raw(), "synthetic"))
    execute(settings, trial, weights_for(trial, 3 * CHUNK), tmp_path, condition="unconstrained",
            sampler_info={"name": "iid"})
    execute(settings, trial, weights_for(trial, 2 * CHUNK), tmp_path, condition="emg_constrained",
            sampler_info={"name": "iid"})
    page = build(tmp_path)
    numbers = json.loads(page.with_suffix(".json").read_text())
    edges = {c: numbers[trial.name][c]["edges"] for c in ("unconstrained", "emg_constrained")}
    assert (edges["unconstrained"]["distinct_vectors"], edges["emg_constrained"]["distinct_vectors"]) == (3 * CHUNK,
                                                                                                      2 * CHUNK)
