"""Execute every notebook headless (``make notebooks``), from a fresh clone, making first the
small runs they read.

    python notebooks/run_all.py [--out build/notebooks] [--samples 200] [NAME ...]

The runs, in ``OUT/runs`` (made once, then reused; prepares go to ``$MCMC_COORD_CACHE``, else
``./cache``): the default subject in both conditions (01, 02, 03, 05, 06 read it; 02 and 05 need
the EMG-constrained one) and four Kainz children, two per group, with a two-group cohort file (04).
Each notebook (jupytext percent format) runs in a fresh ``python3`` kernel of this interpreter,
with its own folder as working directory; the executed ``.ipynb`` is written to ``OUT``. Exit
status 1 if any notebook failed, with the failing cell's error.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: the cohort notebook's members: two per group keep it to four small runs (the shipped cohort has ten)
COHORT_MEMBERS = {"TD": ["kainz2024_TD01", "kainz2024_TD03"], "PA": ["kainz2024_PA01", "kainz2024_PA02"]}
DEFAULT_SUBJECT = "uhlrich2022_sub1"
#: samples of each small run; tests/test_notebooks_cohorts.py makes its runs with make_runs(SAMPLES)
SAMPLES = 200


def make_runs(runs: Path, samples: int, cache: Path | None, log=print) -> dict[str, str]:
    """The small runs the notebooks read (an existing complete run is resumed: nothing to do),
    and the environment that points the notebooks at them."""
    import mcmc_coord as mc
    from mcmc_coord.shipped import config_dir

    configs = config_dir()
    subject = runs / DEFAULT_SUBJECT
    for condition in ("unconstrained", "emg_constrained"):
        log(f"run {DEFAULT_SUBJECT} / {condition}: {samples} samples -> {subject}")
        mc.run(configs / f"{DEFAULT_SUBJECT}.toml", subject, executor="inline", cache=cache,
               overrides={"run.samples": samples, "run.condition": condition})
    for names in COHORT_MEMBERS.values():
        for name in names:
            log(f"run {name}: {samples} samples -> {runs / name}")
            mc.run(configs / f"{name}.toml", runs / name, executor="inline", cache=cache,
                   overrides={"run.samples": samples})
    cohort = runs / "cohort.toml"
    groups = "\n".join(f"{g} = [{', '.join(f'{n!r}'.replace(chr(39), chr(34)) for n in ns)}]"
                       for g, ns in COHORT_MEMBERS.items())
    cohort.write_text(f'name = "notebooks"\nruns = "{runs}"\n[groups]\n{groups}\n')
    env = {"MCMC_COORD_RUN": str(subject), "MCMC_COORD_RUNS": str(runs), "MCMC_COORD_COHORT": str(cohort),
           "MCMC_COORD_CONFIGS": str(configs)}
    if cache is not None:
        env["MCMC_COORD_CACHE"] = str(cache)  # 00 and 06 run small jobs of their own through the API
    return env


def execute(notebook: Path, out: Path, timeout: int = 1200) -> Path:
    """Run one notebook top to bottom in a fresh ``python3`` kernel; the executed ``.ipynb``."""
    import jupytext
    import nbformat
    from nbclient import NotebookClient

    nb = jupytext.read(notebook)
    # the percent-format files carry no kernelspec (the reason `jupytext --execute` finds none):
    # name this interpreter's own ipykernel
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    try:
        NotebookClient(nb, timeout=timeout, kernel_name="python3",
                       resources={"metadata": {"path": str(notebook.parent)}}).execute()
    finally:
        target = out / f"{notebook.stem}.ipynb"
        nbformat.write(nb, target)
    return target


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="*", help="notebooks to run, e.g. 01_bands (default: all)")
    p.add_argument("--out", type=Path, default=Path("build/notebooks"),
                   help="folder for the runs and the executed notebooks (default: build/notebooks)")
    p.add_argument("--samples", type=int, default=SAMPLES, help=f"samples of each small run (default: {SAMPLES})")
    p.add_argument("--cache", type=Path, default=None, help="prepared-trial cache (default: $MCMC_COORD_CACHE, else ./cache)")
    args = p.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    cache = (args.cache or Path(os.environ.get("MCMC_COORD_CACHE", "cache"))).resolve()
    notebooks = sorted(HERE.glob("[0-9]*.py"))
    if args.names:
        notebooks = [n for n in notebooks if n.stem in args.names or n.name in args.names]
        if not notebooks:
            print(f"no notebook named {', '.join(args.names)} in {HERE}", file=sys.stderr)
            return 2
    from mcmc_coord.errors import McmcCoordError

    try:
        env = make_runs(out / "runs", args.samples, cache)
    except McmcCoordError as exc:
        print(f"notebooks: the small runs could not be made: {exc}", file=sys.stderr)
        return 2
    os.environ.update(env)  # the kernels inherit it
    os.environ.pop("MPLBACKEND", None)  # inline figures in the kernel
    failed = []
    for nb in notebooks:
        t0 = time.perf_counter()
        try:
            target = execute(nb, out)
        except Exception as exc:  # a failing cell: report it and go on to the next notebook
            failed.append(nb.stem)
            print(f"FAIL {nb.stem} ({time.perf_counter() - t0:.0f} s): {str(exc).strip().splitlines()[-1]}",
                  file=sys.stderr)
            continue
        print(f"ok   {nb.stem} ({time.perf_counter() - t0:.0f} s) -> {target}", file=sys.stderr)
    print(f"{len(notebooks) - len(failed)} passed, {len(failed)} failed", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
