"""The README stays short and agrees with the docs site; the site's nav and generated pages are whole.

Fast (no mkdocs, no OpenSim): the generators of docs/_gen/pages.py are called directly, as the
mkdocs-gen-files script calls them at build time. `make docs` (CI) builds the site itself strictly.
"""
from __future__ import annotations

import dataclasses
import re
import sys
import typing
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_gen"))
import pages  # noqa: E402

README = (ROOT / "README.md").read_text()


def _block(text: str, heading: str, lang: str) -> str:
    """The first ```lang block after the Markdown heading ``heading``."""
    start = re.search(rf"^#+ {re.escape(heading)}\s*$", text, re.M)
    assert start, f"no heading {heading!r}"
    block = re.search(rf"```{lang}\n(.*?)```", text[start.end():], re.S)
    assert block, f"no ```{lang} block under {heading!r}"
    return block.group(1)


def _commands(block: str) -> list[str]:
    return [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]


def test_readme_is_short():
    assert len(README.splitlines()) <= 160


def test_quick_start_commands_match_the_docs_and_the_makefile():
    readme = _commands(_block(README, "Quick start", "sh"))
    assert readme == ["make run", "make test"]  # CI (.ci/run) runs the README's test command
    assert _commands(_block((DOCS / "index.md").read_text(), "Quick start", "sh")) == readme
    makefile = (ROOT / "Makefile").read_text()
    for command in readme:
        assert re.search(rf"^{command.split()[1]}:", makefile, re.M), command
    assert "make test\n" in (ROOT / ".ci" / "run").read_text() and "make docs" in (ROOT / ".ci" / "run").read_text()


def test_api_example_is_the_docs_first_script():
    readme = _block(README, "Python API", "python")
    assert len(readme.strip().splitlines()) <= 12
    assert _block((DOCS / "guide" / "python-api.md").read_text(), "Python API", "python") == readme


def test_the_picture_is_the_docs_picture():
    assert _block((DOCS / "index.md").read_text(), "The picture", "text") == _block(README, "The picture", "text")


def test_readme_command_list_is_the_cli():
    listed = [line.split()[1] for line in _block(README, "Command line", "text").splitlines() if line.strip()]
    assert sorted(listed) == sorted(pages.cli_commands())  # every command, none that is gone


def test_readme_links_exist():
    targets = re.findall(r"\]\(((?:docs|notebooks)/[^)#]*)", README)
    for target in targets:
        assert (ROOT / target).exists(), target
    for page in ("reliability", "emg", "statistics", "cluster", "getting-started", "performance-notes"):
        assert f"docs/{page}.md" in targets, page  # the Documentation list reaches every top-level page


def test_readme_reliability_section_says_what_is_and_is_not_checked():
    start = re.search(r"^## Reliability\s*$", README, re.M)
    assert start, "no Reliability section"
    section = README[start.end():].split("\n## ")[0]
    assert "(docs/reliability.md)" in section and "Not checked" in section
    assert 3 <= len(section.strip().splitlines()) <= 6


def _nav_paths(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, list):
        return [p for item in node for p in _nav_paths(item)]
    if isinstance(node, dict):
        return [p for value in node.values() for p in _nav_paths(value)]
    return []


def test_every_nav_page_exists():
    nav = _nav_paths(yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"])
    generated = set(pages.generated_pages())
    missing = [p for p in nav if not (DOCS / p).is_file() and p not in generated]
    assert not missing
    assert {f"guide/notebooks/{n}.md" for n in pages.notebook_names()} <= set(nav)  # the gallery is whole
    for helper_page in ("emg.md", "statistics.md", "reliability.md", "cluster.md", "getting-started.md"):
        assert helper_page in nav


def test_every_marker_renders():
    marked = pages.pages_with_markers()
    assert {p.relative_to(DOCS).as_posix() for p in marked} >= {
        "reference/configuration.md", "reference/cli.md", "reference/run-folder.md", "validation.md", "performance.md",
        "statistics.md"}
    for path in marked:
        out = pages.render_page(path.read_text())
        assert "<!-- gen:" not in out, path


def test_configuration_reference_lists_every_key():
    from mcmc_coord import config as c

    text = pages.config()
    for cls, section in [(c.TrialSpec, "trial"), (c.ExternalForceSpec, "[trial.external_forces]"),
                         (c.ContactSpec, "objective.contact"),
                         *[(typing.get_type_hints(c.RunConfig)[s], s) for s in c.SECTIONS[1:]]]:
        part = text.split(f"## `[{section}]`" if not section.startswith("[") else f"## `[{section}]`")[1].split("\n## ")[0]
        for f in dataclasses.fields(cls):
            if not dataclasses.is_dataclass(typing.get_type_hints(cls)[f.name]) and f.name != "external_forces":
                assert f"| `{f.name}` |" in part, (section, f.name)
    # the keys and sections the former README's reference left out
    for key in ("muscle_model", "kinematics", "coupled", "activation_floor", "actuators"):
        assert f"| `{key}` |" in text
    for section in ("emg", "objective", "calibrated", "effects"):
        assert f"## `[{section}]`" in text
    for rule in c.RULES:  # every range rule is shown
        assert rule.expected.replace("|", "\\|") in text, rule.key
    for key in pages.MEANINGS:  # no description of a key that no longer exists
        *sections, leaf = key.split(".")
        obj = c.RunConfig
        for s in sections:
            obj = {"trial": c.TrialSpec}.get(s) or typing.get_type_hints(obj)[s]
        assert leaf in {f.name for f in dataclasses.fields(obj)}, key


@pytest.mark.parametrize("name", ["solver", "run", "validation", "mcmc"])
def test_rendered_numbers_come_from_the_json(name):
    """A headline number of each benchmark appears on its page as the JSON holds it."""
    d = pages._json(name)
    page = pages.render_page((DOCS / ("validation.md" if name in ("validation", "mcmc") else "performance.md")).read_text())
    value = {"solver": lambda: f"**{d['wall_s']} s**", "run": lambda: f"**{d['wall_s']} s**",
             "validation": lambda: f"max difference {d['reference_max_activation_diff']}",
             "mcmc": lambda: f"**{d['targets']['knee_impulse_high'][-1]['extreme']:.3f}**"}[name]()
    assert value in page


def test_statistics_peaks_come_from_peaks_json():
    """docs/statistics.md's peak-1 table is bench/peaks.py's output (planted: a number typed back in)."""
    d = pages._json("peaks")
    last = d["strides"][-1]
    text = (DOCS / "statistics.md").read_text()
    page = pages.render_page(text)
    for rule in ("half_of_stance", "stance_peaks"):
        assert f"| {last['knee'][rule]['bw']:.2f} BW | {last['knee'][rule]['t_s']:.2f} s" in page
    assert "BW at" not in text.split("<!-- gen:statistics_peaks -->")[0].split("## Peak 1 and peak 2")[1]


def test_data_page_agrees_with_the_code_and_getting_started():
    """docs/guide/data.md says what a missing dataset's error says (datasets.how_to_get) and links
    the getting-started Data section (planted: how_to_get naming `make data` again)."""
    from mcmc_coord.datasets import how_to_get

    text = (DOCS / "guide" / "data.md").read_text()
    assert "(../getting-started.md#data)" in text
    said = re.search(r"run (`mcmc-coord data fetch [A-Z]+`)", how_to_get())
    assert said and said.group(1) in text and "MCMC_COORD_DATA" in how_to_get()
    assert "`make data`" not in how_to_get() and "names `make data`" not in text and "file by file" not in text
    assert "pooch" in text and "pooch" in (ROOT / "mcmc_coord" / "datasets.py").read_text()


# pages another branch (fix-emg) rewrites this round; drop them from here once merged clean
NOT_YET_CHECKED: set[str] = set()  # pages still allowed to quote a hand-measured number: none


def test_no_number_is_measured_by_hand():
    """Issue 23: every number comes from a JSON in bench/results or a test, so no page may label a
    number "measured by hand" or "run once each" (planted: the cluster timings typed back in)."""
    for path in DOCS.rglob("*.md"):
        rel = path.relative_to(DOCS).as_posix()
        if rel not in NOT_YET_CHECKED:
            text = path.read_text().lower()
            assert "measured by hand" not in text and "run once each" not in text, rel


def test_architecture_names_modules_that_exist():
    """The hand-written "which module to touch" table names only files and folders the code has."""
    text = (DOCS / "architecture.md").read_text()
    table = text.split("## Which module to touch for what")[1].split("\n## ")[0]
    names = set(re.findall(r"`([\w/]+(?:\.py|\.toml|/))`", table))
    assert len(names) > 20
    files = {p.relative_to(ROOT).as_posix() for p in ROOT.glob("mcmc_coord/**/*")} | {
        p.relative_to(ROOT).as_posix() for p in ROOT.glob("workers/**/*")}
    for name in names:
        stem = name.rstrip("/")
        assert any(f == stem or f.endswith("/" + stem) for f in files), name


def test_emg_headline_numbers_come_from_the_json():
    """docs/emg.md's headline numbers, fitted and before scaling, are bench/results/emg_feasibility.json's
    (rounded as printed): scales per channel, reserves median/p95/max, the knee band ratio, the RAD
    increases and decreases, the Wilcoxon p and effect size. Planted bug caught: the page's
    numbers left from the JSON before the re-run (p = 0.19, r = +0.05, 176 of 200 decreases)."""
    import json

    page = (DOCS / "emg.md").read_text()
    u = json.loads((ROOT / "bench" / "results" / "emg_feasibility.json").read_text())["uhlrich"]
    expected = [f"| {c.removesuffix('_activation')} | {s:.3f} |" for c, s in u["scales"]["scales"].items()]
    labels = {"unconstrained": "unconstrained", "emg_constrained": "EMG-constrained, fitted scales",
              "emg_constrained_unscaled": "EMG-constrained, unscaled (before)"}
    for key, label in labels.items():
        r = u["leg_reserve_max_nm"][key]
        expected.append(f"| {label} | {r['median']:.2f} N·m | {r['p95']:.2f} N·m | {r['max']:.2f} N·m |")
    expected += [f"**{u['knee_bandwidth_ratio']:.3f}** with the fitted scales",
                 f"{u['before_unscaled']['knee_bandwidth_ratio']:.3f} unscaled"]
    for label, t in (("fitted scales", u["table1"]), ("unscaled", u["before_unscaled"]["table1"])):
        for direction in ("increase", "decrease"):
            r = t["rad_knee_pct"][direction]
            expected.append(f"| {label} | {direction} | {r['n']} | {r['mean']:.1f} % | {r['sd']:.1f} % |")
    fitted, before = u["table1"]["wilcoxon_knee_area"], u["before_unscaled"]["table1"]["wilcoxon_knee_area"]
    expected += [f"p = {fitted['p']:.3f}, rank-biserial r = {fitted['effect_size']:+.3f}",
                 f"p = {before['p']:.1e}, r = " + f"{before['effect_size']:+.3f}".replace("-", "−")]  # the page's minus
    missing = [e for e in expected if e not in page]
    assert not missing, missing


def test_architecture_lists_every_module():
    """Every module of the package and of workers/ is named (by file, not only by its folder) in the
    "which module to touch" table, so the table cannot drift behind the code (planted: a new module)."""
    text = (DOCS / "architecture.md").read_text()
    table = text.split("## Which module to touch for what")[1].split("\n## ")[0]
    names = set(re.findall(r"`([\w/]+\.py)`", table))
    modules = [p.relative_to(ROOT / "mcmc_coord").as_posix() for p in (ROOT / "mcmc_coord").rglob("*.py")] + [
        p.relative_to(ROOT).as_posix() for p in (ROOT / "workers").rglob("*.py")]
    missing = [m for m in modules if not m.endswith("__init__.py")
               and not any(m == n or m.endswith("/" + n) for n in names)]
    assert not missing, f"add to docs/architecture.md's table: {missing}"


def test_the_layers_table_is_the_import_contract():
    """docs/architecture.md's layer table lists, row by row, the layers of the import-linter
    contract that ``make lint`` checks (planted: a module moved to another layer in one of them)."""
    import tomllib

    contract = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"][0]
    layers = [sorted(m.strip().removeprefix("mcmc_coord.") for m in re.split(r"[:|]", layer))
              for layer in contract["layers"]]
    text = (DOCS / "architecture.md").read_text()
    table = text.split("## Layers")[1].split("\n## ")[0]
    rows = [line.split("|")[2] for line in table.splitlines() if line.startswith("| L")]
    documented = [sorted(re.findall(r"`([\w.]+)`", cell)) for cell in rows]
    assert documented == layers
    package = {p.stem if p.suffix else p.name for p in (ROOT / "mcmc_coord").iterdir()
               if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()}
    assert package == {m for layer in layers for m in layer}, "every module of the package is in one layer"
