"""Export of one strategy (.sto/.csv/.mat) and the report's SVG/PDF figures, on a small synthetic run.

The run is solved from a synthetic prepared trial (no OpenSim prepare); the exported storages are
read back with OpenSim's own ``TimeSeriesTable``. Each test's docstring names the planted bug it
catches.
"""
import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from mcmc_coord.config import config_from_dict
from mcmc_coord.digests import file_sha256
from mcmc_coord.errors import ConfigError
from mcmc_coord.export import export_strategy, model_joint_bodies
from mcmc_coord.runner import execute
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
from mcmc_coord.store import read_manifest, read_results, read_weights, result_files, write_manifest

from synthetic import synthetic_trial
from mcmc_coord.workflows.run import run_settings

SAMPLES, CHUNK, FRAMES = 24, 8, 8
MUSCLES = ("vaslat", "recfem", "bflh", "semiten", "gasmed")  # knee muscles, so the report has Figs. 7-8
JOINTS = ("hip_l", "walker_knee_l", "ankle_l", "hip_r", "walker_knee_r", "ankle_r")
CHILD = {"hip": "femur", "walker_knee": "tibia", "ankle": "talus"}
KNEE = "jcf_walker_knee_l_res"
# planted samples (none is 0, the first or the last, and each extreme sits in another chunk)
MAX_PEAK, MAX_IMPULSE, MIN_PEAK, MIN_IMPULSE, OTHER_LEG_HIGH, OTHER_LEG_LOW = 13, 5, 20, 9, 17, 2
RAW = {"name": "synthetic", "trial": {"dataset": "synth", "name": "synthetic", "model": "model.osim",
                                      "coordinates": "c", "inverse_dynamics": "i", "grf": "g", "start": 0.0,
                                      "end": 1.0, "leg": "l", "external_loads": "x.xml"},
       "run": {"chunk_size": CHUNK}}


def six_joint_trial():
    """The synthetic trial with knee-muscle names and hip, knee and ankle joints of both legs."""
    t = synthetic_trial(frames=FRAMES, per_leg=len(MUSCLES), seed=3)
    rng = np.random.default_rng(7)
    A = t.n_muscles + len(t.coordinates)
    return dataclasses.replace(
        t, muscles=tuple(f"{m}_{s}" for s in "lr" for m in MUSCLES), joints=JOINTS,
        q=np.random.default_rng(11).uniform(-1, 1, (FRAMES, len(t.all_coordinates))),
        reaction_base=rng.normal(0, 300, (FRAMES, len(JOINTS), 6)),
        reaction_map=rng.normal(0, 0.8, (FRAMES, len(JOINTS), 6, A)))


def write_model(path):
    """An OpenSim 4 model's joint set: offset frames (one chained twice), one socket straight to a body."""
    joints = []
    for name in JOINTS:
        kind, leg = name.rsplit("_", 1)
        parent = {"hip": "pelvis", "walker_knee": f"femur_{leg}", "ankle": f"tibia_{leg}"}[kind]
        child = f"{CHILD[kind]}_{leg}"
        if kind == "ankle":  # child socket names the body directly
            frames, child_socket = "", f"/bodyset/{child}"
        else:  # child offset frame on another offset frame on the body
            frames = (f"<PhysicalOffsetFrame name='{child}_inner'><socket_parent>/bodyset/{child}</socket_parent>"
                      f"</PhysicalOffsetFrame><PhysicalOffsetFrame name='{child}_offset'>"
                      f"<socket_parent>{child}_inner</socket_parent></PhysicalOffsetFrame>")
            child_socket = f"{child}_offset"
        frames += (f"<PhysicalOffsetFrame name='{parent}_offset'><socket_parent>../../bodyset/{parent}"
                   "</socket_parent></PhysicalOffsetFrame>")
        coord = {"hip": "hip_flexion", "walker_knee": "knee_angle", "ankle": "ankle_angle"}[kind] + f"_{leg}"
        joints.append(f"<CustomJoint name='{name}'><socket_parent_frame>{parent}_offset</socket_parent_frame>"
                      f"<socket_child_frame>{child_socket}</socket_child_frame><frames>{frames}</frames>"
                      f"<coordinates><Coordinate name='{coord}'/></coordinates></CustomJoint>")
    pelvis = ("<CustomJoint name='ground_pelvis'><coordinates><Coordinate name='pelvis_tilt'/>"
              "<Coordinate name='pelvis_ty'/></coordinates></CustomJoint>")
    path.write_text("<?xml version='1.0'?><OpenSimDocument Version='40000'><Model name='m'><JointSet><objects>"
                    + pelvis + "".join(joints) + "</objects></JointSet></Model></OpenSimDocument>")


def rewrite_chunk(run, path, table):
    """Replace a chunk (rows reversed, so readers must sort by frame) and keep the manifest's hash true."""
    pq.write_table(table.take(pa.array(np.arange(table.num_rows)[::-1])), path)
    manifest = read_manifest(run)
    for rec in manifest["chunks"].values():
        if (Path(run) / rec["results"]["path"]).resolve() == Path(path).resolve():  # stored relative to the run
            rec["results"]["sha256"] = file_sha256(path)
    write_manifest(run, manifest)


def plant(run):
    """Knee curves whose peak and impulse extremes differ, and an other-leg decoy."""
    values = read_results(run, columns=[KNEE])[KNEE].to_numpy()
    top, low = float(values.max()), float(pc.min(pc.max(read_results(run).group_by("sample").aggregate(
        [(KNEE, "max")])[f"{KNEE}_max"])).as_py())
    spike = np.zeros(FRAMES)
    spike[3] = 1.0
    curves = {MAX_PEAK: (KNEE, 3 * top * spike), MAX_IMPULSE: (KNEE, np.full(FRAMES, 2.5 * top)),
              MIN_PEAK: (KNEE, np.full(FRAMES, 0.5 * low)), MIN_IMPULSE: (KNEE, 0.7 * low * np.roll(spike, 1)),
              OTHER_LEG_HIGH: ("jcf_walker_knee_r_res", np.full(FRAMES, 10 * top)),
              OTHER_LEG_LOW: ("jcf_walker_knee_r_res", np.zeros(FRAMES))}
    for path in result_files(run):
        table = pq.read_table(path)
        samples, frames = table["sample"].to_numpy(), table["frame"].to_numpy()
        for column in {c for c, _ in curves.values()}:
            col = table[column].to_numpy().copy()
            for s, (c, curve) in curves.items():
                if c == column:
                    col[samples == s] = curve[frames[samples == s]]
            table = table.set_column(table.column_names.index(column), column, pa.array(col.astype(np.float32)))
        rewrite_chunk(run, path, table)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    (root / "synth").mkdir()
    write_model(root / "synth" / "model.osim")
    return root


@pytest.fixture(autouse=True)
def _data_env(data_root, monkeypatch):
    monkeypatch.setenv("MCMC_COORD_DATA", str(data_root))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    trial = six_joint_trial()
    sampled = leg_muscles(trial.muscles, "l")
    weights = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=1).draw(SAMPLES))
    out = tmp_path_factory.mktemp("run")
    execute(run_settings(config_from_dict(RAW, "synthetic")), trial, weights, out, condition="unconstrained",
            sampler_info={"name": "iid"})
    plant(out)
    return out


def rows_of(run, sample):
    """The sample's Parquet rows in frame order (pyarrow only)."""
    table = read_results(run)
    return table.filter(pc.equal(table["sample"], sample)).sort_by("frame")


def opensim_table(path):
    import opensim

    t = opensim.TimeSeriesTable(str(path))
    return list(t.getColumnLabels()), np.array(t.getIndependentColumn()), t.getMatrix().to_numpy()


def as_stored(values):
    """What a float32 Parquet value looks like after the text round trip: exact if >= 9 digits were written."""
    return np.asarray(values, dtype=np.float64).astype(np.float32)


def test_sto_files_read_by_opensim_hold_the_parquet_values(run, tmp_path):
    """OpenSim reads the storages; labels and values are the Parquet row's. Catches: labels not
    ``/forceset/<m>/activation`` or ``<coord>_reserve``, values printed with too few digits (%.6g),
    rows not sorted by frame (the chunks are stored in reverse), the wrong sample's rows, reaction
    columns without body names or with the child/parent swapped."""
    res = export_strategy(run, "ref", "sto", tmp_path)
    assert res.sample == 0 and res.trial == "synthetic" and res.condition == "unconstrained"
    rows = rows_of(run, 0)
    muscles = [f"{m}_{s}" for s in "lr" for m in MUSCLES]
    coords = six_joint_trial().coordinates

    labels, time, data = opensim_table(res.files["activation"])
    trial = six_joint_trial()
    joint = {"pelvis": "ground_pelvis", "hip": "hip", "knee": "walker_knee", "ankle": "ankle"}
    states = [f"/jointset/{joint[c.split('_')[0]]}_{c[-1]}/{c}/value" if not c.startswith("pelvis")
              else f"/jointset/ground_pelvis/{c}/value" for c in trial.all_coordinates]
    assert labels == states + [f"/forceset/{m}/activation" for m in muscles]  # the GUI plays a states file
    np.testing.assert_array_equal(time, rows["time"].to_numpy())
    np.testing.assert_array_equal(data[:, :len(states)], trial.q)  # the coordinates, exactly
    np.testing.assert_array_equal(as_stored(data[:, len(states):]),
                                  np.column_stack([rows[f"act_{m}"].to_numpy() for m in muscles]))
    assert "inDegrees=no" in res.files["activation"].read_text().split("endheader")[0]

    labels, _, data = opensim_table(res.files["force"])
    assert labels == muscles + [f"{c}_reserve" for c in coords]
    expected = [rows[f"force_{m}"].to_numpy() for m in muscles] + [rows[f"reserve_{c}"].to_numpy() for c in coords]
    np.testing.assert_array_equal(as_stored(data), np.column_stack(expected))

    labels, _, data = opensim_table(res.files["reaction"])
    prefix = "walker_knee_l_on_tibia_l_in_tibia_l"
    assert labels[4:8] == [f"{prefix}_fx", f"{prefix}_fy", f"{prefix}_fz", f"{prefix}_resultant"]
    assert "ankle_r_on_talus_r_in_talus_r_fx" in labels and "hip_l_on_femur_l_in_femur_l_fz" in labels
    assert not any(lab.endswith(("_mx", "_px")) for lab in labels)
    np.testing.assert_array_equal(as_stored(data[:, 4:8]), np.column_stack(
        [rows[f"jcf_walker_knee_l_{a}"].to_numpy() for a in ("x", "y", "z", "res")]))
    weights = np.loadtxt(res.files["weights"], delimiter=",", skiprows=1)
    np.testing.assert_array_equal(weights, [0.0] + [1.0] * len(muscles))  # sample 0 is all ones
    assert any("moments" in n for n in res.notes)
    assert json.loads(res.files["summary"].read_text())["sample"] == 0


def brute_force_extremes(run):
    """(min, max) sample of the peak of the analysed (left) knee's resultant: pyarrow group-by."""
    peaks = read_results(run, columns=["sample", KNEE]).group_by("sample").aggregate([(KNEE, "max")])
    values = peaks[f"{KNEE}_max"]
    lo = peaks["sample"][pc.index(values, pc.min(values)).as_py()].as_py()
    hi = peaks["sample"][pc.index(values, pc.max(values)).as_py()].as_py()
    return lo, hi


def test_min_and_max_knee_pick_the_planted_peaks(run, tmp_path):
    """Catches: ranking by impulse instead of peak (MIN_IMPULSE/MAX_IMPULSE decoys), the other
    leg's knee (OTHER_LEG_* decoys), argmin/argmax swapped, a row index returned for the sample."""
    lo, hi = brute_force_extremes(run)
    assert (lo, hi) == (MIN_PEAK, MAX_PEAK)
    low = export_strategy(run, "min-knee", "csv", tmp_path / "lo")
    high = export_strategy(run, "max-knee", "csv", tmp_path / "hi")
    assert (low.sample, high.sample) == (MIN_PEAK, MAX_PEAK)
    peak = pc.max(rows_of(run, MAX_PEAK)[KNEE]).as_py() / six_joint_trial().body_weight_n
    assert high.knee_peak_bw == pytest.approx(peak, rel=1e-6) and high.knee_joint == "walker_knee_l"
    exported = np.loadtxt(high.files["reaction"], delimiter=",", skiprows=1)
    header = high.files["reaction"].read_text().splitlines()[0].split(",")
    k = header.index("walker_knee_l_on_tibia_l_in_tibia_l_resultant")
    np.testing.assert_array_equal(as_stored(exported[:, k]), rows_of(run, MAX_PEAK)[KNEE].to_numpy())


def test_csv_and_mat_round_trip(run, tmp_path):
    """Catches: a missing header row or time column, tables transposed or cut in the .mat, column
    headers not a cell array, weights of another sample."""
    from scipy.io import loadmat

    csv_res = export_strategy(run, 7, "csv", tmp_path / "csv")
    mat_res = export_strategy(run, "7", "mat", tmp_path / "mat")
    rows = rows_of(run, 7)
    header = csv_res.files["force"].read_text().splitlines()[0].split(",")
    assert header[0] == "time" and header[1] == "vaslat_l" and header[-1] == "ankle_angle_r_reserve"
    values = np.loadtxt(csv_res.files["force"], delimiter=",", skiprows=1)
    np.testing.assert_array_equal(values[:, 0], rows["time"].to_numpy())
    np.testing.assert_array_equal(as_stored(values[:, 1]), rows["force_vaslat_l"].to_numpy())

    mat = loadmat(mat_res.files["mat"])
    act = mat["activation"][0, 0]
    names = [str(c[0]) for c in act["colheaders"][0]]
    k = names.index("/forceset/vaslat_l/activation")  # after the coordinates' states
    assert names[0] == "/jointset/ground_pelvis/pelvis_tilt/value" and act["data"].shape == (FRAMES, len(names))
    np.testing.assert_array_equal(act["time"][:, 0], rows["time"].to_numpy())
    np.testing.assert_array_equal(as_stored(act["data"][:, k]), rows["act_vaslat_l"].to_numpy())
    wt = read_weights(run)
    wt = wt.filter(pc.equal(wt["sample"], 7))
    w = mat["weights"][0, 0]
    assert [str(c[0]) for c in w["colheaders"][0]][0] == "w_vaslat_l"
    np.testing.assert_array_equal(w["data"][0], [wt[c][0].as_py() for c in wt.column_names[1:]])
    assert int(mat["info"][0, 0]["sample"][0, 0]) == 7


def test_choices_are_config_errors(run, tmp_path):
    """Catches: an unknown sample silently exported as another, several conditions exported without
    asking, a wrong trial name not listed."""
    with pytest.raises(ConfigError, match="0-23"):
        export_strategy(run, 999, "sto", tmp_path)
    with pytest.raises(ConfigError, match="ref, min-knee, max-knee"):
        export_strategy(run, "lowest", "sto", tmp_path)
    two = tmp_path / "two"
    shutil.copytree(run, two)
    base = two / "results" / "trial=synthetic"
    shutil.copytree(base / "condition=unconstrained", base / "condition=emg_constrained")
    manifest = read_manifest(two)  # a second condition is one the manifest lists (readers use no other chunks)
    for key, rec in list(manifest["chunks"].items()):
        manifest["chunks"][key.replace("unconstrained", "emg_constrained")] = {**rec, "condition": "emg_constrained"}
    manifest["plans"]["synthetic/emg_constrained"] = manifest["plans"]["synthetic/unconstrained"]
    write_manifest(two, manifest)
    with pytest.raises(ConfigError, match="emg_constrained.*unconstrained|unconstrained.*emg_constrained"):
        export_strategy(two, "ref", "sto", tmp_path / "x")
    assert export_strategy(two, "ref", "sto", tmp_path / "x", condition="emg_constrained").condition == "emg_constrained"
    with pytest.raises(ConfigError, match="--trial synthetic"):
        export_strategy(two, "ref", "sto", tmp_path / "x", trial="nope")


def test_cli_export(run, tmp_path, capsys):
    """Catches: the subcommand not wired, paths not printed, a bad sample raising a traceback
    instead of exit 2 with one line."""
    from mcmc_coord.cli import main

    assert main(["export", str(run), "--sample", "max-knee", "--format", "mat", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out.split()
    assert any(p.endswith(f"synthetic_unconstrained_sample{MAX_PEAK}.mat") for p in printed)
    assert printed and all(Path(p).is_file() for p in printed)
    assert main(["export", str(run), "--sample", "999", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "0-23" in err[0] and err[0].startswith("mcmc-coord export: error:")


def test_export_never_imports_opensim(run, tmp_path):
    """Catches: any ``import opensim`` reached from the export path (a laptop without OpenSim)."""
    code = ("import sys; sys.modules['opensim'] = None\n"
            "from mcmc_coord.export import export_strategy\n"
            f"export_strategy({str(run)!r}, 'min-knee', 'sto', {str(tmp_path)!r})")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_body_names_of_the_real_models(data_dir):
    """Both model formats the datasets use (OpenSim 4 joint set, 3.3 joints inside bodies).
    Catches: offset-frame names (``tibia_l_offset``) taken for the body, 3.3 models unread."""
    for rel in ("uhlrich2022_sub1/Rajagopal_scaled_Sub1_gasAvoid.osim", "bicer2022_gc5/1_data/Rajagopal2015-scaled.osim"):
        bodies = model_joint_bodies(data_dir / rel)
        assert bodies["walker_knee_l"] == ("femur_l", "tibia_l")
        assert bodies["patellofemoral_r"] == ("femur_r", "patella_r") and bodies["ankle_r"] == ("tibia_r", "talus_r")


def test_reserves_take_the_actuator_files_names(run, tmp_path, data_root):
    """Reserves are named as the configured actuator file (the dataset's ForceSet) names its
    CoordinateActuators; coordinates it lacks keep ``<coordinate>_reserve``, and its pelvis
    residuals (Point/TorqueActuators, which the run does not solve) are named in a note.
    Catches: reserve columns named <coordinate>_reserve whatever the model's force set says."""
    folder = tmp_path / "run"
    shutil.copytree(run, folder)
    manifest = read_manifest(folder)
    manifest["config"].setdefault("reserves", {})["actuators"] = "ForceSet.xml"
    write_manifest(folder, manifest)
    (data_root / "synth" / "ForceSet.xml").write_text(
        "<OpenSimDocument><ForceSet><objects><PointActuator name='FX_residual'><body>pelvis</body></PointActuator>"
        "<CoordinateActuator name='HFL_l'><coordinate>hip_flexion_l</coordinate><optimal_force>2.5</optimal_force>"
        "</CoordinateActuator></objects></ForceSet></OpenSimDocument>")
    res = export_strategy(folder, "ref", "csv", tmp_path / "out")
    header = res.files["force"].read_text().splitlines()[0].split(",")
    coords = six_joint_trial().coordinates
    assert header[-len(coords):] == ["HFL_l" if c == "hip_flexion_l" else f"{c}_reserve" for c in coords]
    assert any("FX_residual" in n and "pelvis_tilt_reserve" in n for n in res.notes)


def test_missing_model_falls_back_with_a_note(run, tmp_path, monkeypatch):
    """Catches: an export that fails (or invents body names) when the model is not on this machine."""
    monkeypatch.setenv("MCMC_COORD_DATA", str(tmp_path / "nowhere"))
    res = export_strategy(run, "ref", "csv", tmp_path)
    header = res.files["reaction"].read_text().splitlines()[0]
    assert "walker_knee_l_on_child_in_child_fx" in header
    assert any("not found" in n for n in res.notes)


def test_report_writes_svg_and_pdf_figures(run):
    """Catches: figures only embedded as PNG, files not listed in the report JSON, empty or
    non-SVG/PDF files, dates or random element ids in them (a second report must give the same bytes)."""
    import matplotlib

    matplotlib.use("Agg")
    from mcmc_coord.report.run import build

    out = build(run)
    listed = json.loads(out.with_suffix(".json").read_text())["figures"]
    names = {p.rsplit("/", 1)[-1] for p in listed}
    for stem in ("synthetic_unconstrained_bands", "synthetic_unconstrained_knee_muscles",
                 "synthetic_unconstrained_extreme_weights"):
        assert {f"{stem}.svg", f"{stem}.pdf"} <= names
    for rel in listed:
        head = (run / rel).read_bytes()[:64]
        assert head.startswith(b"%PDF") if rel.endswith(".pdf") else head.lstrip().startswith((b"<?xml", b"<svg"))
        assert (run / rel).parent == run / "figures"
    first = {rel: (run / rel).read_bytes() for rel in listed}
    build(run)
    assert {rel: (run / rel).read_bytes() for rel in listed} == first
