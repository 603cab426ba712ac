"""HTML pieces shared by the run, cohort and diagnosis pages: embedded figures (also written as
SVG and PDF), tables with readable numbers, and the pages' style."""
from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path

from .. import figures


@dataclass
class FigureFiles:
    """Writes each report figure as ``<folder>/<name>.svg`` and ``.pdf``; ``written`` lists the paths."""

    folder: Path
    written: list[Path] = field(default_factory=list)

    def save(self, fig, name: str) -> None:
        safe = re.sub(r"[^A-Za-z0-9._+-]+", "_", name)  # trial names may hold anything a config allows
        self.written += figures.to_files(fig, self.folder / safe)


def figure_html(fig, files: FigureFiles | None = None, name: str = "") -> str:
    """The PNG tag for the page; with ``files``, the figure is also written as SVG and PDF first."""
    if files is not None:
        files.save(fig, name)
    return f'<img src="data:image/png;base64,{base64.b64encode(figures.to_png(fig)).decode()}">'


def html_table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1e-2 or abs(value) >= 1e4 else f"{value:.2f}"
    return str(value)


STYLE = """body{font-family:sans-serif;max-width:1150px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:.6em 0 1.2em}td,th{border:1px solid #bbb;padding:3px 7px;font-size:13px}
th{background:#eee}img{max-width:100%}h2{border-bottom:1px solid #ccc}.note{color:#555;font-size:13px}
pre{background:#f6f6f6;padding:.6em;font-size:12px;overflow-x:auto}"""


def json_default(o):
    """numpy scalars as Python numbers in a page's JSON beside it."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))
