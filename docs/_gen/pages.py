"""The generated parts of the docs site: everything that would drift if typed by hand.

Each generator reads the code or the benchmark results it documents and returns Markdown:

- ``config``: the configuration reference, from the dataclasses of ``mcmc_coord/config.py``
  (fields, types, defaults, the comments beside them) and its validation ``RULES``;
- ``cli``: the command-line reference, from ``cli.build_parser()`` (argparse's own help);
- ``run_folder``: the run-folder layout and versions, from ``store``'s docstring and the code's
  version constants;
- ``validation_*`` / ``performance_*``: tables rendered from ``bench/results/*.json``;
- notebook pages, from ``notebooks/*.py`` (jupytext percent format).

A hand-written page asks for a part with a marker line ``<!-- gen:NAME -->``; ``render_page``
replaces it. ``gen_pages.py`` (the mkdocs-gen-files script) applies this to every page at build
time, and ``tests/test_docs.py`` checks the same functions without mkdocs. No number on a
validation or performance page is typed here: each comes from a JSON key named beside it.
"""
from __future__ import annotations

import ast
import dataclasses
import io
import json
import os
import re
import tokenize
import typing
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
RESULTS = ROOT / "bench" / "results"
NOTEBOOKS = ROOT / "notebooks"
MARKER = re.compile(r"^<!-- gen:([a-z_]+) -->$", re.M)


def _json(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())


def _src(name: str) -> str:
    """A pointer to the JSON a number came from, shown under each table."""
    return f"`bench/results/{name}.json`"


def _fmt(x, digits: int = 3) -> str:
    """A measured number as the JSON holds it, rounded for reading (never rewritten by hand)."""
    if isinstance(x, bool) or x is None:
        return str(x)
    if isinstance(x, int):
        return f"{x:,}" if abs(x) >= 10_000 else str(x)
    if x != 0 and (abs(x) < 10 ** -digits or abs(x) >= 1e6):
        return f"{x:.1e}"
    return f"{x:.{digits}g}" if abs(x) < 1 else f"{round(x, digits):g}"


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# --- configuration reference -----------------------------------------------------------------------


def _field_comments(path: Path) -> dict[tuple[str, str], tuple[str, str]]:
    """(class, field) -> (the comment block just above the field, the comment beside it).

    A block above a field introduces the fields that follow it (up to the next block), so the
    reference shows it once, before them."""
    text = path.read_text()
    comments: dict[int, str] = {}
    code_lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_lines.add(tok.start[0])
    out = {}
    for node in ast.parse(text).body:
        if not isinstance(node, ast.ClassDef):
            continue
        for item in node.body:
            if not (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)):
                continue
            above, line = [], item.lineno - 1
            while line in comments and line not in code_lines:
                above.insert(0, comments[line])
                line -= 1
            out[(node.name, item.target.id)] = (" ".join(above), comments.get(item.lineno, ""))
    return out


#: what the fields without a comment in config.py mean (a test checks that every key still exists)
MEANINGS = {
    "trial.dataset": "dataset folder under the data root (see Data)",
    "trial.name": "trial name: the `trial=` partition of the results",
    "trial.model": "the OpenSim model (`.osim`), relative to the dataset folder",
    "trial.coordinates": "inverse-kinematics coordinates (`.mot`/`.sto`)",
    "trial.grf": "ground reaction forces (`.mot`/`.sto`)",
    "trial.start": "start of the analysed window (s)",
    "trial.end": "end of the analysed window (s)",
    "trial.leg": "the analysed leg: its muscles get the sampled weights",
    "trial.emg": "EMG file (for `[emg]`), relative to the dataset folder",
    "model.skip_coordinates": "coordinates left out of moment matching",
    "reserves.ipsilateral_strength": "reserve strength on the analysed leg's coordinates",
    "reserves.weight": "weight `w_r` of the squared reserve controls in the objective",
    "reactions.on": "the body the reaction acts on",
    "reactions.expressed_in": "the frame the reaction is expressed in",
    "reactions.knee_intercondylar_m": "distance (m) between the knee's medial and lateral contact points, centred on the joint centre: the medial/lateral split of the knee force (Winby et al. 2009)",
    "run.samples": "weight vectors to solve, sample 0 = all ones",
    "run.sampler": "how weight vectors are drawn (see Samplers)",
    "run.seed": "seed of the sampler",
    "run.condition": "`emg_constrained` holds EMG-mapped activations near their EMG",
    "run.levels": "the weight levels a muscle can take",
    "run.weight_file": "weights to replay (`sampler = \"replay\"`): `.mat` or CSV/Parquet with `w_<muscle>` columns",
    "run.chunk_size": "samples per task and per Parquet file",
    "run.beta": "inverse temperature of a tempered target",
    "run.ladder": "rung spacing: adapted toward equal swap rates, or fixed geometric",
    "emg.c1": "activation dynamics coefficient C1 (eq. 1)",
    "emg.c2": "activation dynamics coefficient C2 (eq. 1)",
    "emg.shape": "activation dynamics shape factor A (eq. 2)",
    "emg.delay_s": "electromechanical delay (s)",
    "objective.contact.form": "`linear` (the paper's) or `squared`",
    "objective.contact.alpha": "weight of the contact-force term",
    "calibrated.fibre_length": "per-muscle factors on the optimal fibre length (applied by prepare)",
    "calibrated.tendon_slack_length": "per-muscle factors on the tendon slack length (applied by prepare)",
    "calibrated.source": "what produced the factors",
}


def _toml(value) -> str:
    if value is None:
        return "(not set)"
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, str):
        return f'`"{value}"`' if value else '`""`'
    if isinstance(value, (tuple, list)):
        return "`[" + ", ".join(_toml(v).strip("`") for v in value) + "]`"
    if isinstance(value, dict):
        return "`{}`" if not value else f"`{value}`"
    if isinstance(value, float) and value.is_integer():
        return f"`{int(value)}`" if abs(value) < 1e15 else f"`{value}`"
    return f"`{value}`"


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        return _toml(f.default)
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        value = f.default_factory()  # type: ignore[misc]
        return "(table below)" if dataclasses.is_dataclass(value) else _toml(value)
    return "**required**"


def _escape(text: str) -> str:
    return text.replace("|", "\\|")


def config() -> str:
    """One table per TOML section: key, type, default, what it means, the range it must satisfy."""
    from mcmc_coord import config as c

    comments = _field_comments(Path(c.__file__))
    rules: dict[str, list[str]] = {}
    for rule in c.RULES:
        rules.setdefault(rule.key, []).append(("each: " if rule.each else "") + rule.expected)
    sections = [("name", None), ("trial", c.TrialSpec), ("[trial.external_forces]", c.ExternalForceSpec),
                *[(s, None) for s in c.SECTIONS[1:]]]
    hints_run = typing.get_type_hints(c.RunConfig)
    out = []
    for key, cls in sections:
        if key == "name":
            out.append("## `name`\n\nThe run's name (default: the file name without `.toml`); it names the "
                       "default run folder `runs/<name>`.\n")
            continue
        cls = cls or hints_run[key]
        out += _section(key, cls, comments, rules, c)
        if key == "objective":
            out += _section("objective.contact", c.ContactSpec, comments, rules, c)
    out.append("## Presets\n\nA preset (`diagnose --preset NAME`, `config.PRESETS`) is a named set of the "
               "settings above:\n")
    for name, changes in c.PRESETS.items():
        items = ", ".join(f"`{sec}.{k} = {json.dumps(v)}`" for sec, table in changes.items() for k, v in table.items())
        out.append(f"- `{name}`: {items}")
    return "\n".join(out) + "\n"


def _section(key: str, cls, comments, rules, c) -> list[str]:
    prefix = "trial.external_forces" if key.startswith("[trial.external") else key
    title = "[[trial.external_forces]]" if prefix == "trial.external_forces" else f"[{key}]"
    lines = [f"## `{title}`\n"]
    doc = (cls.__doc__ or "").strip()
    if doc and not doc.startswith(cls.__name__ + "("):  # dataclasses write a signature when undocumented
        lines.append(re.sub(r"\s+", " ", doc).replace("``", "`") + "\n")
    hints = typing.get_type_hints(cls)
    rows: list[list] = []

    def flush():
        if rows:
            lines.append(_table(["key", "type", "default", "meaning", "must be"], rows) + "\n")
            rows.clear()

    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp) or f.name == "external_forces":
            continue
        block, beside = comments.get((cls.__name__, f.name), ("", ""))
        if block:  # a comment block introduces the fields after it
            flush()
            lines.append(block.replace("``", "`") + "\n")
        note = beside or MEANINGS.get(f"{prefix}.{f.name}", "")
        checks = "; ".join(rules.get(f"{prefix}.{f.name}", []))
        rows.append([f"`{f.name}`", _escape(c._describe(tp)), _escape(_default(f)),
                     _escape(note.replace("``", "`")), _escape(checks)])
    flush()
    return lines


# --- command-line reference ------------------------------------------------------------------------


def cli() -> str:
    """``mcmc-coord --help`` and every ``mcmc-coord COMMAND --help``, as argparse prints them."""
    os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal; the page must not depend on it
    from mcmc_coord.cli import build_parser

    parser = build_parser()
    out = ["## `mcmc-coord`\n", "```text", parser.format_help().rstrip(), "```\n"]
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sp in sub.choices.items():
        out += [f"## `mcmc-coord {name}`\n", "```text", sp.format_help().rstrip(), "```\n"]
    return "\n".join(out)


def cli_commands() -> list[str]:
    os.environ["COLUMNS"] = "100"
    from mcmc_coord.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    return list(sub.choices)


# --- run folder ------------------------------------------------------------------------------------


def run_folder() -> str:
    from mcmc_coord import store

    doc = (store.__doc__ or "").split("\n\n", 1)[1].replace("``", "`")
    doc = doc.replace("::\n", ":\n\n```text", 1)
    head, _, rest = doc.partition("```text")
    block, _, tail = rest.partition("\n\n")
    return f"{head}```text{block}\n```\n\n{tail}\n"


def run_folder_versions() -> str:
    from mcmc_coord import __version__, trial

    return _table(["what", "version", "where it is recorded"], [
        ["package (`mcmc_coord.__version__`)", f"`{__version__}`",
         "`manifest.json` → `versions` (with OpenSim's), and every plan"],
        ["prepared-trial format (`trial.FORMAT_VERSION`)", f"`{trial.FORMAT_VERSION}`",
         "`trial.json` → `format_version` in the cache; another version is prepared again"],
    ]) + "\n"


# --- validation ------------------------------------------------------------------------------------

#: the criterion of each reference check and the test that asserts it (thresholds, not measurements)
CRITERIA = {
    "r": ("r >= 0.99, RMSE <= 2 % of max isometric force", "tests/test_reference_so.py"),
    "act": ("< 0.02", "tests/test_reference_so.py"),
    "jcf": ("<= 1.5 % BW", "tests/test_reference_so.py"),
    "jra": ("<= 0.1 % BW", "tests/test_prepare_opensim.py"),
    "osqp": ("<= 1e-5, <= 1e-6 N.m", "tests/test_reference_so.py"),
}


def validation_reference() -> str:
    v, s = _json("validation"), _json("solver")
    jcf = v["reference_jcf_resultant_max_diff_pct_bw"]
    rows = [
        ["reference settings, all weights 1, vs `reference_so/` (MATLAB + OpenSim): 20 strongest muscles",
         f"r >= {v['reference_top20_muscles_min_r']}, RMSE <= {v['reference_top20_muscles_max_rmse_pct_fmax']} % of "
         "max isometric force", *CRITERIA["r"]],
        ["same, activations", f"max difference {v['reference_max_activation_diff']}", *CRITERIA["act"]],
        ["same, hip / knee / ankle / patellofemoral resultant contact force, both legs",
         f"max difference {min(jcf.values())}-{max(jcf.values())} % BW", *CRITERIA["jcf"]],
        ["contact-force map vs OpenSim's JointReaction on the same forces",
         f"{_fmt(v['joint_reaction_analysis_max_diff_pct_bw'])} % BW", *CRITERIA["jra"]],
        [f"fast path vs osqp, {s['osqp_samples']} weight vectors x {s['frames']} frames",
         f"max activation difference {_fmt(s['max_activation_diff_vs_osqp'])}, moments matched to "
         f"{_fmt(s['max_moment_residual'])} N.m", *CRITERIA["osqp"]],
        ["`report = \"reference\"` (post-hoc forces) vs the matched moments",
         f"moment error up to {v['reference_report_moment_residual_nm']} N.m (consistent forces: "
         f"{_fmt(v['consistent_forces_moment_residual_nm'])} N.m)", "shown for comparison", "bench/run.py"],
    ]
    per_joint = _table(["joint", "max difference vs reference (% BW)",
                        "consistent forces vs reference (% BW)"],
                       [[f"`{j}`", jcf[j], v["consistent_forces_jcf_vs_reference_max_diff_pct_bw"][j]] for j in jcf])
    return (_table(["check", "result", "criterion", "asserted in"], rows)
            + f"\n\nPer joint ({_src('validation')}, trial `{v['trial']}`):\n\n" + per_joint
            + f"\n\nSources: {_src('validation')}, {_src('solver')} (`make bench`).\n")


def validation_preset() -> str:
    p = _json("preset_fidelity")
    rows = []
    for t in p["trials"]:
        r = list(t["rmse_bw"].values())
        rows.append([t["trial"], f"`{t['config']}`", t["frames"], *(_fmt(x, 4) for x in r),
                     t["opensim_failed_frames"], "pass" if t["pass"] else "**fail**"])
    return (f"OpenSim set up as: {p['opensim_setup']}. Preset: {p['preset']}. RMSE over the analysed "
            f"stance in BW; criterion <= {p['tolerance_bw']} BW on every trial "
            f"(all pass: **{p['all_pass']}**).\n\n"
            + _table(["trial", "configuration", "frames", "hip", "knee", "ankle", "OpenSim failed frames",
                      "result"], rows)
            + f"\n\nSource: {_src('preset_fidelity')} (`python bench/preset_fidelity.py`).\n")


def _withheld_table(w: dict) -> str:
    rows = []
    for name, m in w["models"].items():
        s = m["summary"]
        effects = [r for r in m["rows"] if r["truth"] != "none" and not r.get("pair")]
        right = sum(r["family_right"] for r in effects)
        controls = [r["verdict"] for r in m["rows"] if r["truth"] == "none"]
        secs = [r["seconds"] for r in m["rows"]]
        osim = [x["opensim"] for x in secs if x.get("opensim")]  # 0: the OpenSim data came from the cache
        diag = [x["diagnosis"] for x in secs if x.get("diagnosis") is not None]
        rows.append([name, f"`{m['config']}`", f"{right}/{len(effects)}",
                     ", ".join(f"`{c}`" for c in controls), s["strength_magnitude_error_max"],
                     s["exponent_error_max"],
                     f"{min(osim):g}-{max(osim):g}" if osim else "cached",
                     f"{min(diag):g}-{max(diag):g}" if diag else ""])
    o = w["overall"]
    effects = [r for m in w["models"].values() for r in m["rows"] if r["truth"] != "none" and not r.get("pair")]
    right = sum(r["family_right"] for r in effects)
    in_set = sum(r["in_verdict_set"] for r in effects)
    controls = [r for m in w["models"].values() for r in m["rows"] if r["truth"] == "none"]
    none = sum(r["verdict"] == "none" for r in controls)
    t = w["targets"]
    at_edge = sum(any(bool(v) for v in (r["truth_at_edge"] or {}).values()) for r in effects)
    summary = (f"Over the {o['cases']} cases: **{right} of {len(effects)}** effect cases get the planted family as "
               f"verdict ({o['family_right_pct']} %; target {t['family_right_pct']} %), the planted effect is in "
               f"the verdict's set in {in_set} of {len(effects)}; **{none} of {len(controls)}** controls are "
               f"`none` (target {t['control_none_pct']} %). Strength magnitudes are within "
               f"{o['strength_magnitude_error_max']} (mean {o['strength_magnitude_error_mean']}; target "
               f"{t['strength_magnitude_error']}), the exponent within {o['exponent_error_max']} (target "
               f"{t['exponent_error']}); {at_edge} fits of the planted effect sit at a range edge.")
    misses = [(name, r) for name, m in w["models"].items() for r in m["rows"]
              if r["truth"] != "none" and not r.get("pair") and not r["family_right"]]
    miss = "".join(f"\n\nMissed: {name} `{r['case']}`, verdict `{r['verdict']}` (verdict set: "
                   + ", ".join(f"`{e}`" for e in r["verdict_effects"]) + ")." for name, r in misses)
    return (summary + miss + _withheld_pairs(w) + "\n\n"
            + _table(["model", "configuration", "family right", "control", "strength error max",
                      "exponent error max", "OpenSim s / case", "diagnosis s / case"], rows) + "\n")


def _withheld_pairs(w: dict) -> str:
    """The two-effect cases (``pair`` rows), when the benchmark has them."""
    pairs = [(name, r) for name, m in w["models"].items() for r in m["rows"] if r.get("pair")]
    if not pairs:
        return ""
    o, t = w["overall"], w["targets"]
    named = sum(r["both_named"] for _, r in pairs)
    exact = sum(r["pair_right"] for _, r in pairs)
    models = len({name for name, _ in pairs})
    head = (f"\n\nTwo effects at once ({len(pairs)} cases on {models} models, `diagnosis.pairs`): both planted "
            f"effects named in **{named} of {len(pairs)}** ({o['pair_both_named_pct']} %; target "
            f"{t.get('pair_both_named_pct', 80.0)} %), the verdict is exactly the planted pair in {exact}; "
            f"magnitudes of the planted pair's fit within {o['pair_magnitude_error_max']}.\n\n")
    rows = [[name, f"`{r['case']}`", f"`{r['verdict']}`", "yes" if r["both_named"] else "no",
             r["magnitude_error"], (r.get("best_pair") or [None, None])[1]] for name, r in pairs]
    return head + _table(["model", "case", "verdict", "both named", "magnitude error max",
                          "gain over best single (% of gap)"], rows)


def validation_withheld() -> str:
    w = _json("withheld")
    return (f"Generator: {w['generator']}. Diagnosis: {w['diagnosis']}. Passive-force cases: "
            f"{w['passive_force_cases']}. Contact penalty in the library: {w['penalty_in_library']}.\n\n"
            + _withheld_table(w) + f"\nSource: {_src('withheld')} (`python bench/withheld.py`).\n")


def validation_withheld_penalty() -> str:
    w = _json("withheld_penalty")
    return (f"The same cases with the contact-force penalty in the library (penalty in the library: "
            f"{w['penalty_in_library']}):\n\n" + _withheld_table(w)
            + f"\nSource: {_src('withheld_penalty')} (`python bench/withheld.py --models GC5_ss1,PA02 "
            "--out bench/results/withheld_penalty.json`).\n")


def validation_invivo() -> str:
    v = _json("invivo")
    rows = []
    phys, obj = v["held_out_best_physical"], v["held_out_best_objective"]
    split = all("compartments" in p for p in phys["per_trial"].values())  # medial/lateral, when the run has them

    def compartments(p):
        after = p["compartments"]["after"]
        return [f"{after['knee_medial']['rmse_bw']} / {after['knee_lateral']['rmse_bw']}"]

    for trial, p in phys["per_trial"].items():
        o = obj["per_trial"][trial]
        rows.append([trial, p["before_bw"], f"{p['after_bw']} (`{p['effect']}`)", f"{o['after_bw']} (`{o['effect']}`)"]
                    + (compartments(p) if split else []))
    rows.append(["mean / max", "", f"{phys['mean_after_bw']} / {phys['max_after_bw']}",
                 f"{obj['mean_after_bw']} / {obj['max_after_bw']}"] + ([""] if split else []))
    return (f"Data: {v['data']}. Verdict `{v['verdict']}` ({v['verdict_params']}); named as indistinguishable: "
            + ", ".join(f"`{e}`" for e in v["verdict_effects"])
            + f" (identifiable: {v['identifiable']}). Target: held-out knee RMSE <= {v['target_held_out_rmse_bw']} BW "
            f"(met with the best physical effect: **{phys['meets_target']}**, with the best objective change: "
            f"**{obj['meets_target']}**). Wall time {v['wall_s']:g} s.\n\n"
            + _table(["trial", "plain model (BW)", "held out, best physical effect (BW)",
                      "held out, best objective change (BW)"]
                     + (["held out, best physical effect: medial / lateral (BW)"] if split else []), rows)
            + f"\n\nSource: {_src('invivo')} ({v['note']}).\n")


def _mcmc_rows(d: dict) -> list[list]:
    names = {0: "edge", 1: "target"}
    rows = []
    for target, runs in d["targets"].items():
        for r in runs:
            rung = r["extreme_rung"]
            label = names.get(rung, "hot") if r["target_rung"] == 1 else str(rung)
            rows.append([target.rsplit("_", 1)[1], f"{r['budget'] // 1000}k", r["seed"], f"**{r['extreme']:.3f}**",
                         f"{rung} ({label})", f"{r['iid_best']:.3f}", f"{r['rhat']:.3f}", round(r["ess_bulk"]),
                         round(r["ess_tail"]), f"{r['wall_s']:g} s"])
    return rows


def validation_mcmc() -> str:
    d = _json("mcmc")
    s = d["settings"]
    runs = [r for rs in d["targets"].values() for r in rs]
    further = sum(r["more_extreme_than_iid"] for r in runs)
    big = [r for r in runs if r["budget"] == max(d["budgets"])]
    small = [r for r in runs if r["budget"] == min(d["budgets"])]
    text = (f"The {d['statistic']} of `{d['config']}`, settings: {s['chains']} chains x "
            f"({s['edge_rungs']} edge rung at beta_max {s['beta_max']} + {s['rungs']} rungs from 1 down to "
            f"{s['beta_min']}), beta {s['beta']}, {s['proposal_size']} muscles per proposal, proposal "
            f"`{s['proposal']}`, adaptation over the first {s['adapt_fraction']:.0%} of the steps; tempering seeds "
            f"{s['seeds']}; iid = the best of {d['iid']['seeds']} seeds at the same number of solves. "
            "\"Reached on rung\": the rung whose proposal gave the extreme (0 = the edge rung, 1 = the target's, "
            "the cold chain).\n\n"
            + _table(["edge", "solves", "seed", "tempering", "reached on rung", "iid (best)", "cold-chain R-hat",
                      "bulk ESS", "tail ESS", "wall time"], _mcmc_rows(d))
            + f"\n\nTempering reaches further than the best iid seed in **{further} of {len(runs)}** runs. At "
            f"{max(d['budgets']):,} solves the cold-chain R-hat is {min(r['rhat'] for r in big):.3f}-"
            f"{max(r['rhat'] for r in big):.3f} and the bulk ESS {min(round(r['ess_bulk']) for r in big)}-"
            f"{max(round(r['ess_bulk']) for r in big)}. At {min(d['budgets']):,} solves ({small[0]['steps']} steps) "
            f"{sum(bool(r['warnings']) for r in small)} of {len(small)} runs warn that the cold chain has not "
            f"converged. The edge rung (0) gave {sum(r['extreme_rung'] == 0 for r in runs)} of the {len(runs)} "
            f"extremes, {sum(r['extreme_rung'] == 0 for r in d['targets']['knee_impulse_high'])} of "
            f"{len(d['targets']['knee_impulse_high'])} on the high edge.\n\n"
            f"Source: {_src('mcmc')} (`python bench/mcmc.py`).\n")
    return text


# --- performance -----------------------------------------------------------------------------------

#: the targets the benchmarks were set (specifications, not measurements; the JSONs that carry their
#: own target, diagnose.json and cluster.json, are read instead)
TARGETS = {"solver_wall_s": 30, "peak_rss_gib": 4, "emg_ratio": 1.5, "run_wall_s": 60, "analysis_s": 5}


# --- performance (tables) --------------------------------------------------------------------------------


def performance_solver() -> str:
    s = _json("solver")
    e = s["emg_constrained"]
    rows = [
        ["wall time, 10,000 weight vectors" if s["samples"] == 10000 else f"wall time, {s['samples']} samples",
         f"best of {s['repeats']}: **{s['wall_s']} s** (all: {', '.join(map(str, s['wall_s_all']))}; target <= "
         f"{TARGETS['solver_wall_s']} s)"],
        ["osqp through qpsolvers, same problems", f"{s['osqp_s_per_sample']} s per sample (sequential, "
         f"{s['osqp_samples']} samples)"],
        ["speed-up vs osqp", f"{s['speedup_vs_osqp']:g}x ({s['speedup_vs_osqp_per_core']:g}x per core)"],
        ["the published route (MATLAB fmincon + JointReaction), same work", f"{s['published_solver_hours_same_work']} h"],
        [f"peak memory (parent + {s['workers']} workers)", f"{s['peak_rss_mib']} MiB (parent "
         f"{s['peak_rss_parent_mib']}, a worker {s['peak_rss_worker_mib']}; target <= {TARGETS['peak_rss_gib']} GiB)"],
        ["mean Newton iterations per frame", s["newton_iterations_mean"]],
        ["all converged / qpsolvers fallbacks", f"{s['all_converged']} / {s['qp_fallbacks']}"],
        ["EMG-constrained, same weight vectors", f"best {e['wall_s']} s: **{e['ratio_to_unconstrained']}x** the "
         f"unconstrained solve (target {TARGETS['emg_ratio']}x); {e['newton_iterations_mean']} Newton iterations, "
         f"{e['qp_fallbacks']} fallbacks"],
    ]
    m = s["machine"]
    return (f"{s['samples']:,} weight vectors x {s['frames']} frames x {s['muscles']} muscles ({s['reserves']} "
            f"reserves), {s['tendon_mode']} tendons, contact forces of {s['joints']} joints, {s['workers']} worker "
            f"processes, chunks of {s['chunk_size']}; machine: {m['cpus']} CPUs, Python {m['python']}.\n\n"
            + _table(["", ""], rows) + f"\n\nSource: {_src('solver')} (`make bench`).\n")


def performance_run() -> str:
    r = _json("run")
    f = r["linear_fit_2_workers"]
    rows = [[x["samples"], x["workers"], f"{x['wall_s']} s", x["samples_per_s"], f"{x['parquet_mib']} MiB"]
            for x in r["series"]]
    return (f"`make run` on `{r['config']}` end to end (CLI and cluster start, Parquet, diagnostics; prepared "
            f"trial cached): **{r['wall_s']} s** for {r['samples']:,} samples with {r['workers']} workers (target <= "
            f"{TARGETS['run_wall_s']} s); "
            f"speed-up 2 vs 1 workers {r['speedup_2_vs_1_workers']}x. Linear in the samples: {f['fixed_s']} s "
            f"fixed + {f['s_per_1000_samples']} s per 1,000 samples (R^2 {f['r2']}).\n\n"
            + _table(["samples", "workers", "wall time", "samples/s", "Parquet"], rows)
            + f"\n\nSource: {_src('run')} (`make bench`).\n")


def performance_cluster() -> str:
    c = _json("cluster")
    rows = [[x["repeat"], x["workers"], f"{x['wall_s']} s", f"{x['chunks_s']} s", x["samples_per_s"]]
            for x in c["runs"]]
    b1, b2 = c["best"]["1"], c["best"]["2"]
    return (f"Setup: {c['setup']}; `{c['config']}`, {c['samples']:,} samples in chunks of {c['chunk_size']}. "
            f"Best of the alternating runs, first to last chunk: 1 worker {b1['chunks_s']} s, 2 workers "
            f"{b2['chunks_s']} s: **{c['ratio']}x** (end to end {c['ratio_end_to_end']}x; target "
            f"{c['target_ratio']}x, met: {c['meets_target']}). Load average at the end: "
            f"{c['machine']['load_average_at_end']}.\n\n"
            + _table(["repeat", "workers", "wall time", "first to last chunk", "samples/s"], rows)
            + f"\n\nSource: {_src('cluster')} (`python bench/cluster.py`).\n")


def performance_perf() -> str:
    """``perf.json``: issue 24's done-when list as ratios measured within one ``bench/perf.py`` run."""
    r = _json("perf")
    t, ok = r["targets"], r.get("meets", {})
    s, d, c = r["solver"], r.get("diagnosis"), r.get("cohort")

    def met(key):
        return {True: "met", False: "**not met**", None: "not measured"}[ok.get(key)]

    rows = [
        ["dense matmul (the yardstick)", f"{r['dense_matmul']['gflops']} GFLOP/s on {r['dense_matmul']['threads']} "
         f"threads (after the run: {r['dense_matmul']['gflops_after']})", "", ""],
        [f"solver, {s['samples']:,} x {s['frames']} frames", f"{s['wall_s']} s, {s['gflops']} GFLOP/s on the estimate",
         f"{s['fraction_of_dense']:.1%} of dense", f">= {t['solver_fraction_of_dense']:.0%}: {met('solver')}"],
        [f"iid {r['iid']['samples']:,} end to end", f"{r['iid']['wall_s']} s", f"{r['iid']['ratio_to_solver']}x the solver",
         f"<= {t['iid_ratio_to_solver']}x: {met('iid')}"],
        [f"tempering {r['tempering']['solves']:,} solves", f"{r['tempering']['wall_s']} s",
         f"{r['tempering']['ratio_to_iid']}x iid", f"<= {t['tempering_ratio_to_iid']}x: {met('tempering')}"],
    ]
    if d:
        rows += [[f"diagnosis, one trial ({d['one_trial']['trial']}, {d['one_trial']['effects']} effects)",
                  f"{d['one_trial']['wall_s']} s", "", f"<= {t['diagnosis_one_trial_s']} s: {met('diagnosis_one_trial')}"],
                 ["in-vivo diagnosis, 5 GC5 trials", f"{d['invivo']['wall_s']} s", "",
                  f"<= {t['invivo_five_trials_s']} s: {met('invivo')}"]]
    if c:
        rows.append([f"cohort replay, {c['members']} children x {c['samples_per_member']:,}", f"{c['wall_s']} s",
                     f"{c['ratio_to_10_children_solver']}x (10 x one child's solver, {c['child_solver']['wall_s']} s)",
                     f"<= {t['cohort_ratio_to_10_children_solver']}x: {met('cohort')}"])
    m = r["machine"]
    return (_table(["measure", "measured", "ratio", "target"], rows)
            + f"\n\n{m['cpus']} CPUs, Python {m['python']}; {r['wall_s_total']} s in all. "
            f"Source: {_src('perf')} (`python bench/perf.py`, the last step of `make bench`).\n")


def performance_other() -> str:
    a, d, m = _json("analysis"), _json("diagnose"), _json("mcmc")
    p, w = _json("preset_fidelity"), _json("withheld")
    osim = [t["seconds"]["opensim"] for t in p["trials"]]
    preset = [t["seconds"]["preset_prepare_and_solve"] for t in p["trials"]]
    per_case = [r["seconds"] for mm in w["models"].values() for r in mm["rows"]]
    wo = [x["opensim"] for x in per_case if x.get("opensim")]  # 0: cached
    wd = [x["diagnosis"] for x in per_case if x.get("diagnosis") is not None]
    temper = [r["wall_s"] for rs in m["targets"].values() for r in rs if r["budget"] == 10000]
    rows = [
        ["analysis: all tables of one trial", f"{a['one_condition_all_tables_s']} s ({a['samples']:,} samples; "
         f"reading {a['read_s']} s)", _src("analysis")],
        ["analysis: both conditions and their comparison", f"{a['two_conditions_and_comparison_s']} s (target <= "
         f"{TARGETS['analysis_s']} s)", _src("analysis")],
        [f"`diagnose`, one trial ({d['trial']}), {d['effects']} effects, {d['mc_samples']}-sample band",
         f"{d['wall_s']} s (target {d['target_s']} s)", _src("diagnose")],
        ["replica exchange, 10,000 solves", f"{min(temper):g}-{max(temper):g} s", _src("mcmc")],
        ["iid, 10,000 draws (same benchmark)", f"{min(m['iid']['wall_s_10000']):g}-{max(m['iid']['wall_s_10000']):g} s",
         _src("mcmc")],
        ["OpenSim SO + JointReaction per trial (yardstick)", f"{min(osim):g}-{max(osim):g} s", _src("preset_fidelity")],
        ["opensim-so preset, prepare + solve per trial", f"{min(preset):g}-{max(preset):g} s", _src("preset_fidelity")],
        ["withheld effects: OpenSim per case", f"{min(wo):g}-{max(wo):g} s", _src("withheld")],
        ["withheld effects: diagnosis per case", f"{min(wd):g}-{max(wd):g} s", _src("withheld")],
    ]
    return _table(["what", "time", "source"], rows) + "\n"


# --- architecture ---------------------------------------------------------------------------------


def _first_sentence(doc: str) -> str:
    para = " ".join(doc.strip().split("\n\n")[0].split())
    for m in re.finditer(r"\.\s", para):
        if not re.search(r"(\b(Fig|Figs|eq|eqs|e\.g|i\.e|cf|al)|\d)$", para[:m.start()]):
            return para[:m.start() + 1]
    return para


def modules() -> str:
    """Every module of the package and of ``workers/`` with the first line of its docstring (read
    with ``ast``: nothing is imported, so OpenSim is not needed)."""
    rows = []
    for package in ("mcmc_coord", "workers"):
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            rows.append([f"`{rel}`", _escape(_first_sentence(doc).replace("``", "`"))])
    return _table(["module", "what it is"], rows) + "\n"


# --- notebooks -------------------------------------------------------------------------------------


def notebook_names() -> list[str]:
    return sorted(p.stem for p in NOTEBOOKS.glob("[0-9]*.py"))


def notebook_page(name: str) -> str:
    """A notebook as a page: its Markdown cells as text, its code cells as Python blocks, and how to
    run it under its title."""
    import jupytext

    nb = jupytext.read(NOTEBOOKS / f"{name}.py", fmt="py:percent")
    out = []
    for cell in nb.cells:
        text = cell.source.strip()
        if text:
            out.append(text + "\n" if cell.cell_type == "markdown" else f"```python\n{text}\n```\n")
    run_it = (f"!!! note \"Run it\"\n    `notebooks/{name}.py` (jupytext percent format): "
              f"`jupytext --to notebook notebooks/{name}.py` opens it in Jupyter; the tests execute it headless.\n")
    if out and out[0].startswith("# "):
        title, _, rest = out[0].partition("\n")
        out[0:1] = [title + "\n", run_it] + ([rest.lstrip("\n")] if rest.strip() else [])
    else:
        out[0:0] = [f"# {name}\n", run_it]
    return "\n".join(out)


def notebook_title(name: str) -> str:
    import jupytext

    nb = jupytext.read(NOTEBOOKS / f"{name}.py", fmt="py:percent")
    for cell in nb.cells:
        for line in cell.source.splitlines():
            if cell.cell_type == "markdown" and line.startswith("# "):
                return line[2:].strip()
    return name


def notebook_gallery() -> str:
    rows = [[f"[{notebook_title(n)}]({n}.md)", f"`notebooks/{n}.py`"] for n in notebook_names()]
    return _table(["notebook", "source"], rows) + "\n"


# --- statistics: where peak 1 lands (bench/peaks.py) -------------------------------------------------


def statistics_peaks() -> str:
    """The before/after table of peak 1 on the last stride, and the per-stride summary."""
    d = _json("peaks")
    strides = d["strides"]
    last = strides[-1]

    def cell(rec: dict, rule: str, kind: str) -> list[str]:
        v = rec[kind][rule]
        return [f"{v['bw']:.2f} BW", f"{v['t_s']:.2f} s (+{v['t_s'] - rec['contact_s']:.2f} s after contact)"]

    rows = [["before (maxima of each half of stance)", *cell(last, "half_of_stance", "knee"),
             *cell(last, "half_of_stance", "hip")],
            ["now (`stance_peaks`)", *cell(last, "stance_peaks", "knee"), *cell(last, "stance_peaks", "hip")]]
    table = _table(["", "knee peak 1", "at", "hip peak 1", "at"], rows)
    after = lambda rec, key: rec["knee"][key]["t_s"] - rec["contact_s"]  # noqa: E731
    moved = [r["stride"] for r in strides if r["knee"]["half_of_stance"]["t_s"] != r["knee"]["stance_peaks"]["t_s"]]
    new = [after(r, "stance_peaks") for r in strides]
    grf = [r["knee"]["grf_peak1_s"] - r["contact_s"] for r in strides]
    first, k2 = strides[0], last["knee"]["peak2"]
    return (f"On the stride {last['start_s']:.2f}-{last['end_s']:.2f} s (foot contact at {last['contact_s']:.2f} s, "
            f"GRF peak 1 at {last['knee']['grf_peak1_s']:.2f} s), EMG-hybrid mode:\n\n{table}\n\n"
            f"Peak 2: knee {k2['bw']:.2f} BW at {k2['t_s']:.2f} s. On the {len(strides)} consecutive strides that "
            f"`calibrate --strides {len(strides)}` cuts, the old rule put the knee peak 1 elsewhere than "
            f"`stance_peaks` in strides {', '.join(map(str, moved)) or 'none'} "
            f"(as early as +{min(after(r, 'half_of_stance') for r in strides if r['stride'] in moved):.2f} s after contact: "
            f"the transient); `stance_peaks` puts it at +{min(new):.2f} to +{max(new):.2f} s on every stride, "
            f"GRF peak 1 being at +{min(grf):.2f} to +{max(grf):.2f} s. The configured stride "
            f"({first['start_s']:.2f}-{first['end_s']:.2f} s) is stride 1 (knee "
            f"{first['knee']['stance_peaks']['bw']:.2f} BW at {first['knee']['stance_peaks']['t_s']:.2f} s by both "
            f"rules). From {_src('peaks')} (`{d['command']}`).\n")


# --- assembly --------------------------------------------------------------------------------------

PARTS: dict[str, Callable[[], str]] = {
    "config": config, "cli": cli, "run_folder": run_folder, "run_folder_versions": run_folder_versions,
    "validation_reference": validation_reference, "validation_preset": validation_preset,
    "validation_withheld": validation_withheld, "validation_withheld_penalty": validation_withheld_penalty,
    "validation_invivo": validation_invivo, "validation_mcmc": validation_mcmc,
    "performance_solver": performance_solver, "performance_run": performance_run,
    "performance_cluster": performance_cluster, "performance_other": performance_other,
    "performance_perf": performance_perf,
    "notebook_gallery": notebook_gallery, "modules": modules, "statistics_peaks": statistics_peaks,
}


def render_page(text: str) -> str:
    """Replace every ``<!-- gen:NAME -->`` line by its generated Markdown."""
    def part(match: re.Match) -> str:
        name = match.group(1)
        if name not in PARTS:
            raise KeyError(f"docs marker gen:{name} has no generator (known: {', '.join(PARTS)})")
        return PARTS[name]().rstrip()
    return MARKER.sub(part, text)


def generated_pages() -> dict[str, str]:
    """Pages that exist only at build time (relative to docs/): one per notebook."""
    return {f"guide/notebooks/{n}.md": notebook_page(n) for n in notebook_names()}


def pages_with_markers() -> list[Path]:
    return sorted(p for p in DOCS.rglob("*.md") if MARKER.search(p.read_text()))
