"""The notebooks run top to bottom, and the cohort command makes its tables, on small runs."""
import json
import sys


import pytest

from mcmc_coord.cli import main

from conftest import CONFIGS, ROOT

pytestmark = pytest.mark.slow
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9]*.py"))
MEMBERS = {"TD": ["kainz2024_TD01", "kainz2024_TD03"], "PA": ["kainz2024_PA01", "kainz2024_PA02"]}


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory, cache_dir):
    runs = tmp_path_factory.mktemp("runs")
    common = ["--cache", str(cache_dir), "--scheduler", "inline"]
    uhlrich = str(CONFIGS / "uhlrich2022_sub1.toml")
    for condition in ("unconstrained", "emg_constrained"):
        assert main(["run", uhlrich, "--samples", "500", "--condition", condition, "--out",
                     str(runs / "uhlrich2022_sub1"), *common]) == 0
    for names in MEMBERS.values():
        for name in names:
            assert main(["run", str(CONFIGS / f"{name}.toml"), "--samples", "200", "--out", str(runs / name), *common]) == 0
    cohort = runs / "cohort.toml"
    groups = "\n".join(f'{g} = [{", ".join(repr(n).replace(chr(39), chr(34)) for n in ns)}]' for g, ns in MEMBERS.items())
    cohort.write_text(f'name = "small"\nruns = "{runs}"\n[groups]\n{groups}\n')
    return runs, cohort


def test_cohort_command(small_runs, tmp_path, capsys):
    runs, cohort = small_runs
    assert main(["cohort", str(cohort), "--samples", "200", "--out", str(tmp_path / "out")]) == 0
    tables = json.loads((tmp_path / "out" / "cohort.json").read_text())
    assert set(tables["subjects"]) == {n for ns in MEMBERS.values() for n in ns}
    assert tables["tests"]["TD vs PA"]["knee_stance_bw"]["test"] == "Mann-Whitney U"
    md = (tmp_path / "out" / "cohort.md").read_text()
    assert "Avg TD" in md and "Avg PA" in md
    assert (tmp_path / "out" / "cohort.html").stat().st_size > 10_000


def test_cohort_without_runs_names_the_command(small_runs, tmp_path, capsys):
    runs, cohort = small_runs
    assert main(["cohort", str(cohort), "--samples", "300", "--out", str(tmp_path / "x")]) == 2
    assert "--run-missing" in capsys.readouterr().err


def test_report_of_a_run_with_both_conditions(small_runs, tmp_path):
    runs, _ = small_runs
    assert main(["report", str(runs / "uhlrich2022_sub1"), "--out", str(tmp_path / "r.html")]) == 0
    page = (tmp_path / "r.html").read_text()
    assert page.count("data:image/png;base64") >= 8 and "Wilcoxon" in page
    numbers = json.loads((tmp_path / "r.json").read_text())["walking_baseline1"]
    assert 0 < numbers["comparison"]["bandwidth_ratio"]["knee"] < 1


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(notebook, small_runs, monkeypatch, cache_dir, tmp_path):
    import nbformat

    sys.path.insert(0, str(ROOT / "notebooks"))
    import run_all

    runs, cohort = small_runs
    monkeypatch.setenv("MCMC_COORD_RUN", str(runs / "uhlrich2022_sub1"))
    monkeypatch.setenv("MCMC_COORD_COHORT", str(cohort))
    monkeypatch.setenv("MCMC_COORD_RUNS", str(runs))
    monkeypatch.setenv("MCMC_COORD_CONFIGS", str(CONFIGS))
    monkeypatch.setenv("MCMC_COORD_CACHE", str(cache_dir))  # 00_quickstart prepares through the API
    monkeypatch.delenv("MPLBACKEND", raising=False)
    # make notebooks' own runner (notebooks/run_all.py): it raises on the first failing cell; what
    # is left to check is that figures show
    nb = nbformat.read(run_all.execute(notebook, tmp_path, timeout=600), as_version=4)
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    if "plt." in notebook.read_text() or "figures." in notebook.read_text():
        assert images, f"{notebook.name} drew no figure"


def test_reading_and_reporting_a_run_never_imports_opensim(small_runs, tmp_path):
    """A laptop without OpenSim (or a notebook server) can analyse a run made elsewhere.
    Planted bug this catches: any ``import opensim`` reached from report/analysis code."""
    import subprocess
    import sys

    runs, _ = small_runs
    code = ("import sys; sys.modules['opensim'] = None\n"  # any import of opensim now raises ImportError
            "from mcmc_coord.cli import main\n"
            f"sys.exit(main(['report', {str(runs / 'uhlrich2022_sub1')!r}, '--out', {str(tmp_path / 'r.html')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "r.html").is_file()
