"""Calibrated optimal fibre and tendon slack lengths are carried through: a configuration's
``[calibrated] fibre_length`` / ``tendon_slack_length`` make ``workflows.prepare.prepare`` (which
run, modes and diagnose all go through) return the trial with those muscles' tables made by
OpenSim at the changed lengths, cached; ``calibrated_config_text`` writes them; a calibrated run
records its calibration file and SHA-256.

The reference is independent of ``opensim_io.lengths``: the model file itself is edited (the
lengths multiplied in its XML) and extracted by the ordinary prepare. A short window (six frames)
keeps both extractions to seconds.
"""
import json
import re
import shutil

import numpy as np
import pytest

from mcmc_coord.config import load_config

from conftest import CONFIGS

#: (fibre, tendon slack) factors, inside specs.LENGTH_BOUNDS; soleus: tendon only, vasmed: fibre only
PLANTED = {"soleus_l": (1.0, 0.96), "vasmed_l": (1.05, 1.0)}
WINDOW = {"trial.start": 11.0, "trial.end": 11.1}
FILES = ("Rajagopal_scaled_Sub1_gasAvoid.osim", "results_ik.sto", "results_id.sto", "walking_baseline1_forces.mot",
         "EMG_allMuscles.sto")
TABLES = ("active_capacity", "passive_force", "tendon_force")


def _scaled_model(text: str, lengths: dict) -> str:
    """The .osim text with each named muscle's optimal fibre and tendon slack length multiplied."""
    for muscle, (fibre, tendon) in lengths.items():
        start = text.index(f'<Millard2012EquilibriumMuscle name="{muscle}">')
        end = text.index("</Millard2012EquilibriumMuscle>", start)
        block = text[start:end]
        for tag, factor in (("optimal_fiber_length", fibre), ("tendon_slack_length", tendon)):
            block = re.sub(rf"<{tag}>([^<]+)</{tag}>", lambda m, f=factor, t=tag: f"<{t}>{float(m[1]) * f!r}</{t}>",
                           block, count=1)
        text = text[:start] + block + text[end:]
    return text


@pytest.fixture(scope="module")
def world(tmp_path_factory, data_dir):
    """A data root with the Uhlrich trial's files and a copy of its model with PLANTED lengths."""
    root = tmp_path_factory.mktemp("data")
    folder = root / "uhlrich2022_sub1"
    folder.mkdir()
    for name in FILES:
        shutil.copyfile(data_dir / "uhlrich2022_sub1" / name, folder / name)
    text = (folder / FILES[0]).read_text()
    (folder / "scaled.osim").write_text(_scaled_model(text, PLANTED))
    return root


def _calibrated_raw(lengths: dict) -> dict:
    return {"calibrated.fibre_length": {m: f for m, (f, _) in lengths.items()},
            "calibrated.tendon_slack_length": {m: t for m, (_, t) in lengths.items()}}


def test_prepared_trial_of_calibrated_lengths_holds_opensims_tables_at_them(world, cache_dir, monkeypatch):
    """Planted bugs this catches: the lengths not applied in prepare; fibre and tendon factors
    swapped; the re-tabulated trial not cached (OpenSim called on the second prepare); the cache
    entry's key not its own (a worker's TrialRef would load the base tables)."""
    from mcmc_coord.trial import PreparedTrial
    from mcmc_coord.workflows.prepare import prepare

    path = CONFIGS / "uhlrich2022_sub1.toml"
    plain, plain_folder = prepare(load_config(path, WINDOW), cache=cache_dir, data_root=world)
    edited, _ = prepare(load_config(path, {**WINDOW, "trial.model": "scaled.osim"}), cache=cache_dir, data_root=world)
    cal_cfg = load_config(path, {**WINDOW, **_calibrated_raw(PLANTED)})
    _, folder = prepare(cal_cfg, cache=cache_dir, data_root=world)
    shutil.rmtree(folder)  # made now, whatever the (shared) test cache held
    cal, folder = prepare(cal_cfg, cache=cache_dir, data_root=world)
    assert plain.n_frames >= 5 and cal.muscles == plain.muscles == edited.muscles
    fmax = plain.max_isometric_force.max()
    for name in TABLES:
        a, b = getattr(cal, name), getattr(edited, name)
        # OpenSim at the changed lengths (the docs: "tabulated exactly"): to 1e-9 of the largest
        # muscle's max isometric force
        assert np.abs(a - b).max() <= 1e-9 * fmax, (name, np.abs(a - b).max())
    for m in PLANTED:  # and the lengths matter: tens of newtons on these muscles
        k = plain.muscles.index(m)
        assert np.abs(cal.tendon_force[:, :, k] - plain.tendon_force[:, :, k]).max() > 10.0, m
    others = [k for k, m in enumerate(plain.muscles) if m not in PLANTED]
    assert all(np.array_equal(getattr(cal, n)[:, :, others], getattr(plain, n)[:, :, others]) for n in TABLES)
    assert np.array_equal(cal.moment_arms, plain.moment_arms)
    assert cal.meta["lengths"] == {m: {"fibre": f, "tendon": t} for m, (f, t) in PLANTED.items()}
    # its own cache entry, with its own key: what a worker's TrialRef loads
    assert folder != plain_folder and cal.cache_key != plain.cache_key
    stored = PreparedTrial.load(folder)
    assert stored.cache_key == cal.cache_key and np.array_equal(stored.tendon_force, cal.tendon_force)
    # a second prepare reads the entry: no OpenSim
    import mcmc_coord.opensim_io.lengths as lengths

    def no_opensim(*a, **k):
        raise AssertionError("OpenSim called again for cached calibrated lengths")

    monkeypatch.setattr(lengths, "with_lengths", no_opensim)
    again, again_folder = prepare(cal_cfg, cache=cache_dir, data_root=world)
    assert again_folder == folder and np.array_equal(again.active_capacity, cal.active_capacity)
    # the same muscles at other lengths: another entry (the factors are part of its key), so OpenSim again
    with pytest.raises(AssertionError, match="OpenSim called again"):
        prepare(load_config(path, {**WINDOW, **_calibrated_raw({**PLANTED, "soleus_l": (1.0, 0.97)})}),
                cache=cache_dir, data_root=world)


def test_calibrated_config_text_round_trip_carries_strengths_dynamics_and_lengths(world, cache_dir, tmp_path):
    """Written by ``calibrated_config_text``, loaded and prepared: the strengths, dynamics and
    lengths are the calibration's, and the trial records the file and its SHA-256. Planted bugs:
    the lengths not written (the old behaviour); written but under a key prepare does not read."""
    from mcmc_coord.calibration import CalibrationReport, CalibrationResult
    from mcmc_coord.digests import file_sha256
    from mcmc_coord.opensim_io.lengths import with_lengths
    from mcmc_coord.workflows.calibrate import calibrated_config_text
    from mcmc_coord.workflows.prepare import prepare, prepare_spec, trial_files

    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml", WINDOW)
    res = CalibrationResult(("soleus_l", "vasmed_l"), {"soleus_l": 1.5, "vasmed_l": 0.8},
                            {"shape": -0.2, "c1": -0.6, "c2": -0.4}, 1.0, 0.5, 10, 1.0, lengths=dict(PLANTED))
    path = tmp_path / "cal.toml"
    path.write_text(calibrated_config_text(cfg, CalibrationReport(res, ["s1"], {}, "minMoments", "emg_hybrid")))
    cal = load_config(path, WINDOW)  # the text is the source file's, without the test's window
    assert cal.calibrated.strength == {"soleus_l": 1.5, "vasmed_l": 0.8}
    assert cal.emg.activation_dynamics and (cal.emg.shape, cal.emg.c1, cal.emg.c2) == (-0.2, -0.6, -0.4)
    assert cal.calibrated.lengths == PLANTED
    trial, _ = prepare(cal, cache=cache_dir, data_root=world)
    plain, _ = prepare(cfg, cache=cache_dir, data_root=world)
    expected = with_lengths(prepare_spec(cfg), trial_files(cfg, world), plain, PLANTED)
    for name in TABLES:
        assert np.array_equal(getattr(trial, name), getattr(expected, name)), name
    assert not np.array_equal(trial.tendon_force, plain.tendon_force)
    record = trial.meta["calibrated"]
    assert record["file"] == str(path.resolve()) and record["sha256"] == file_sha256(path)
    assert record["lengths"] == sorted(PLANTED) and record["strength"] == ["soleus_l", "vasmed_l"]
    assert "calibrated" not in plain.meta


def test_calibrated_lengths_are_checked_against_the_model_and_the_bounds(world, cache_dir):
    """Bad input: a muscle the model lacks (after prepare) and a factor outside the calibration's
    bounds (before) are one-line configuration errors."""
    from mcmc_coord.errors import ConfigError
    from mcmc_coord.workflows.prepare import prepare

    path = CONFIGS / "uhlrich2022_sub1.toml"
    with pytest.raises(ConfigError, match="calibrated.tendon_slack_length.soleus_l must be a factor"):
        load_config(path, {**WINDOW, "calibrated.tendon_slack_length": {"soleus_l": 1.5}})
    with pytest.raises(ConfigError, match="muscle_model"):
        load_config(path, {**WINDOW, "calibrated.fibre_length": {"soleus_l": 1.01}, "model.muscle_model": "opensim_so",
                           "model.kinematics": "opensim", "model.coupled": "project"})
    with pytest.raises(ConfigError, match="calibrated.fibre_length names muscle.*nosuch_l"):
        prepare(load_config(path, {**WINDOW, "calibrated.fibre_length": {"nosuch_l": 1.01}}), cache=cache_dir,
                data_root=world)


def test_a_calibrated_run_records_its_calibration_and_an_uncalibrated_one_does_not(cache_dir, tmp_path):
    """The run's trial info and plan name the calibration file and its SHA-256, and its plan's
    trial cache key is the re-tabulated trial's. Planted bug: the record not written."""
    from mcmc_coord import api
    from mcmc_coord.digests import file_sha256
    from mcmc_coord.store import RunLayout

    raw = (CONFIGS / "uhlrich2022_sub1.toml").read_text()
    raw += '\n[calibrated]\nfibre_length = { vasmed_l = 1.05 }\nsource = "test"\n'
    path = tmp_path / "cal.toml"
    path.write_text(raw)
    overrides = {**WINDOW, "run.samples": 2, "run.chunk_size": 2}
    infos = {}
    for label, config in (("cal", path), ("plain", CONFIGS / "uhlrich2022_sub1.toml")):
        out = tmp_path / label
        api.run(config, out, overrides=overrides, cache=cache_dir)
        infos[label] = (json.loads(RunLayout(out).trial_info("walking_baseline1").read_text()),
                        json.loads((out / "manifest.json").read_text()))
    info, manifest = infos["cal"]
    assert info["calibrated"]["sha256"] == file_sha256(path) and info["calibrated"]["lengths"] == ["vasmed_l"]
    plans = [p for p in manifest["plans"].values()] if "plans" in manifest else []
    assert plans and all(p["calibrated"] == info["calibrated"] for p in plans)
    assert info["cache_key"] != infos["plain"][0]["cache_key"]
    assert "calibrated" not in infos["plain"][0]
    assert all("calibrated" not in p for p in infos["plain"][1].get("plans", {}).values())


def test_modes_and_diagnose_use_the_calibrated_lengths(cache_dir):
    """``modes`` and ``diagnose`` prepare through ``workflows.prepare``: their trial is the one
    re-tabulated at the configuration's lengths (with its strengths on top). Planted bug: a
    workflow preparing the base trial (e.g. calling ``opensim_io.prepare.extract`` itself)."""
    from mcmc_coord.emg_modes import mode_metrics, run_mode
    from mcmc_coord.opensim_io.lengths import with_lengths
    from mcmc_coord.workflows.diagnose import _prepare_logged
    from mcmc_coord.workflows.inputs import emg_targets_for
    from mcmc_coord.workflows.modes import modes_for_config
    from mcmc_coord.workflows.prepare import prepare, prepare_spec, trial_files

    path = CONFIGS / "uhlrich2022_sub1.toml"
    fixed = {**WINDOW, "emg.scale": "none"}  # not fitted: the fit prepares two more stances
    plain_cfg = load_config(path, fixed)
    cal_cfg = load_config(path, {**fixed, **_calibrated_raw(PLANTED), "calibrated.strength": {"soleus_l": 1.2}})
    plain, _ = prepare(plain_cfg, cache=cache_dir)
    expected = with_lengths(prepare_spec(plain_cfg), trial_files(plain_cfg), plain, PLANTED)
    k = plain.muscles.index("soleus_l")
    diagnosed = _prepare_logged(cal_cfg, cache_dir, lambda msg: None)
    assert np.allclose(diagnosed.tendon_force[:, :, k], 1.2 * expected.tendon_force[:, :, k], rtol=1e-12, atol=0)
    k = plain.muscles.index("vasmed_l")
    assert np.array_equal(diagnosed.active_capacity[:, :, k], expected.active_capacity[:, :, k])
    report = modes_for_config(cal_cfg, cache=cache_dir)
    strength = np.ones(plain.n_muscles)
    strength[plain.muscles.index("soleus_l")] = 1.2
    targets = emg_targets_for(cal_cfg, expected).values
    e = cal_cfg.emg
    so = run_mode("static_optimisation", expected, targets, alpha=e.assisted_alpha, beta=e.assisted_beta,
                  gamma=e.assisted_gamma, strength=strength[None])
    def same(a, b):  # NaN metrics (a channel without variance) compare equal as JSON
        return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)

    assert same(report.metrics["static_optimisation"], mode_metrics(expected, so, targets))
    assert not same(modes_for_config(plain_cfg, cache=cache_dir).metrics["static_optimisation"],
                    report.metrics["static_optimisation"])


def test_uncalibrated_settings_are_those_before_calibrated_lengths_existed():
    """A run records ``cfg.to_dict()`` in its plan, and a resume must match it: the new keys
    appear only when set, so a run folder made before them resumes. Planted bug: the empty
    length tables kept in ``to_dict``."""
    path = CONFIGS / "uhlrich2022_sub1.toml"
    assert load_config(path).to_dict()["calibrated"] == {"strength": {}, "source": ""}
    cal = load_config(path, {"calibrated.fibre_length": {"soleus_l": 1.01}}).to_dict()["calibrated"]
    assert cal["fibre_length"] == {"soleus_l": 1.01} and "tendon_slack_length" not in cal


@pytest.fixture(scope="module")
def gc5_world(tmp_path_factory, data_dir):
    """A data root with the GC5 dataset and a copy of its model with PLANTED lengths (a second
    shipped model: OpenSim 3.3 format, computed inverse dynamics, coupled knee columns)."""
    root = tmp_path_factory.mktemp("gc5")
    shutil.copytree(data_dir / "bicer2022_gc5", root / "bicer2022_gc5")
    model = root / "bicer2022_gc5" / "1_data" / "Rajagopal2015-scaled.osim"
    (model.parent / "scaled.osim").write_text(_scaled_model(model.read_text(), PLANTED))
    return root


def test_calibrated_lengths_hold_opensims_tables_on_a_second_model(gc5_world, cache_dir):
    """The same agreement on GC5 (the lengths were built and checked on Uhlrich): the calibrated
    prepare's tables equal the extraction of the model file with the lengths written into it.
    Planted bugs: the lengths not applied; fibre and tendon factors swapped."""
    from mcmc_coord.workflows.prepare import prepare

    path = CONFIGS / "bicer2022_gc5_ss1.toml"
    window = {"trial.start": 0.2, "trial.end": 0.3}
    plain, _ = prepare(load_config(path, window), cache=cache_dir, data_root=gc5_world)
    edited, _ = prepare(load_config(path, {**window, "trial.model": "1_data/scaled.osim"}), cache=cache_dir,
                        data_root=gc5_world)
    cal, _ = prepare(load_config(path, {**window, **_calibrated_raw(PLANTED)}), cache=cache_dir, data_root=gc5_world)
    fmax = plain.max_isometric_force.max()
    for name in TABLES:
        assert np.abs(getattr(cal, name) - getattr(edited, name)).max() <= 1e-9 * fmax, name
    for m in PLANTED:
        k = plain.muscles.index(m)
        assert np.abs(cal.tendon_force[:, :, k] - plain.tendon_force[:, :, k]).max() > 10.0, m
