"""mkdocs-gen-files script: fills the ``<!-- gen:NAME -->`` markers and adds the notebook pages.

The content comes from ``pages.py`` (code, configuration dataclasses, argparse, bench/results),
so the site cannot disagree with the code it documents.
"""
import sys
from pathlib import Path

import mkdocs_gen_files

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parents[1])]  # pages.py, and the checkout's mcmc_coord
import pages  # noqa: E402

for path in pages.pages_with_markers():
    rel = path.relative_to(pages.DOCS).as_posix()
    with mkdocs_gen_files.open(rel, "w") as f:
        f.write(pages.render_page(path.read_text()))

for rel, text in pages.generated_pages().items():
    with mkdocs_gen_files.open(rel, "w") as f:
        f.write(text)
