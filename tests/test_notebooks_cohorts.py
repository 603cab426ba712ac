"""The notebooks run top to bottom and print what the library computes on the same runs, and the
cohort command makes its tables, on small runs."""
import json
import re
import sys
from pathlib import Path

import pytest

from mcmc_coord.cli import main

from conftest import ROOT

pytestmark = pytest.mark.slow
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9]*.py"))
sys.path.insert(0, str(ROOT / "notebooks"))
import run_all  # noqa: E402  `make notebooks`' own runner: the same runs, the same executor

MEMBERS = run_all.COHORT_MEMBERS


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory, cache_dir):
    """The runs `make notebooks` makes (run_all.make_runs, its default sample count), and the
    environment it gives the notebooks."""
    runs = tmp_path_factory.mktemp("runs")
    env = run_all.make_runs(runs, run_all.SAMPLES, cache_dir, log=lambda message: None)
    return runs, Path(env["MCMC_COORD_COHORT"]), env


def test_cohort_command(small_runs, tmp_path, capsys):
    runs, cohort, _ = small_runs
    assert main(["cohort", str(cohort), "--samples", str(run_all.SAMPLES), "--out", str(tmp_path / "out")]) == 0
    tables = json.loads((tmp_path / "out" / "cohort.json").read_text())
    assert set(tables["subjects"]) == {n for ns in MEMBERS.values() for n in ns}
    assert tables["tests"]["TD vs PA"]["knee_stance_bw"]["test"] == "Mann-Whitney U"
    md = (tmp_path / "out" / "cohort.md").read_text()
    assert "Avg TD" in md and "Avg PA" in md
    assert (tmp_path / "out" / "cohort.html").stat().st_size > 10_000


def test_cohort_without_runs_names_the_command(small_runs, tmp_path, capsys):
    runs, cohort, _ = small_runs
    assert main(["cohort", str(cohort), "--samples", str(run_all.SAMPLES + 100), "--out", str(tmp_path / "x")]) == 2
    assert "--run-missing" in capsys.readouterr().err


def test_report_of_a_run_with_both_conditions(small_runs, tmp_path):
    runs, _, _ = small_runs
    assert main(["report", str(runs / "uhlrich2022_sub1"), "--out", str(tmp_path / "r.html")]) == 0
    page = (tmp_path / "r.html").read_text()
    assert page.count("data:image/png;base64") >= 8 and "Wilcoxon" in page
    numbers = json.loads((tmp_path / "r.json").read_text())["walking_baseline1"]
    assert 0 < numbers["comparison"]["bandwidth_ratio"]["knee"] < 1


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(notebook, small_runs, monkeypatch, tmp_path):
    import nbformat

    _, _, env = small_runs
    for name, value in env.items():  # exactly what run_all.main puts in the kernels' environment
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("MPLBACKEND", raising=False)
    # make notebooks' own runner (notebooks/run_all.py): it raises on the first failing cell; what
    # is left to check is that figures show
    nb = nbformat.read(run_all.execute(notebook, tmp_path, timeout=600), as_version=4)
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    if "plt." in notebook.read_text() or "figures." in notebook.read_text():
        assert images, f"{notebook.name} drew no figure"
    check = PRINTED_CHECKS.get(notebook.stem)
    if check is not None:
        check(printed(nb), Path(env["MCMC_COORD_RUN"]))


def printed(nb) -> str:
    """Everything the notebook's cells printed (stdout), in order."""
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                   if o.get("output_type") == "stream" and o.get("name") == "stdout")


def json_blocks(text: str) -> list:
    """The JSON objects printed with ``json.dumps(..., indent=1)`` (each starts a line with '{')."""
    decoder, out = json.JSONDecoder(), []
    for match in re.finditer(r"^\{", text, flags=re.M):
        try:
            out.append(decoder.raw_decode(text[match.start():])[0])
        except json.JSONDecodeError:
            pass
    return out


def same_json(value):
    return json.loads(json.dumps(value))


def check_quickstart(text, subject):
    """00 makes its own 200-sample run of the default subject (another folder, chunks of 100): the
    same rows and the same peak knee force as the test's run of that subject, read from its files."""
    from mcmc_coord.store import read_results

    table = read_results(subject, columns=["frame", "jcf_walker_knee_l_res"], condition="unconstrained")
    frames = int(table["frame"].to_numpy().max()) + 1
    peak = round(float(table["jcf_walker_knee_l_res"].to_numpy().max()), 1)
    assert f"{run_all.SAMPLES * frames} rows; peak knee resultant {peak} N" in text, text[-2000:]


def check_bands(text, subject):
    """01's Table 2 and 3 numbers are the library's summary of the unconstrained bands."""
    import mcmc_coord as mc
    from mcmc_coord.analysis.bands import summarise

    bands = mc.open_run(subject).bands(condition="unconstrained")
    assert f"{bands.trial} {run_all.SAMPLES} solutions" in text
    summary = summarise(bands)
    assert json_blocks(text)[:2] == [same_json(summary["table2_knee_peaks"]), same_json(summary["table3_stance"])]


def check_comparison(text, subject):
    """02's band width ratios are ``compare_conditions`` on the run's two conditions, and EMG
    tracking narrows the knee band (ratio below 1)."""
    import mcmc_coord as mc
    from mcmc_coord.analysis.compare import compare_conditions

    run = mc.open_run(subject)
    comparison = compare_conditions(run.bands(condition="unconstrained"), run.bands(condition="emg_constrained"))
    keys = ("bandwidth_ratio", "bandwidth_ratio_between_peaks", "rad_knee_pct")
    assert json_blocks(text)[0] == same_json({k: comparison[k] for k in keys})
    assert 0 < comparison["bandwidth_ratio"]["knee"] < 1


def check_papers(text, subject):
    """05's all-sample knee band width ratio is 02's (``compare_conditions`` without a reserve
    filter): the reserve threshold it passes changes only the filtered numbers."""
    import mcmc_coord as mc
    from mcmc_coord.analysis.compare import compare_conditions

    run = mc.open_run(subject)
    ratio = compare_conditions(run.bands(condition="unconstrained"),
                               run.bands(condition="emg_constrained"))["bandwidth_ratio"]["knee"]
    assert f"knee band width ratio, all {run_all.SAMPLES} weight vectors: {ratio:.3f}" in text, text[:2000]


#: what each notebook prints, checked against the library on the same run (planted bugs, each
#: caught: 01 and 02 reading the EMG-constrained bands where they say unconstrained, 05 comparing
#: the conditions the other way round, 00's run seeded differently from the one it repeats)
PRINTED_CHECKS = {"00_quickstart": check_quickstart, "01_bands": check_bands,
                  "02_emg_vs_unconstrained": check_comparison, "05_papers": check_papers}


def test_reading_and_reporting_a_run_never_imports_opensim(small_runs, tmp_path):
    """A laptop without OpenSim (or a notebook server) can analyse a run made elsewhere.
    Planted bug this catches: any ``import opensim`` reached from report/analysis code."""
    import subprocess
    import sys

    runs, _, _ = small_runs
    code = ("import sys; sys.modules['opensim'] = None\n"  # any import of opensim now raises ImportError
            "from mcmc_coord.cli import main\n"
            f"sys.exit(main(['report', {str(runs / 'uhlrich2022_sub1')!r}, '--out', {str(tmp_path / 'r.html')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "r.html").is_file()
