"""The report's blocks rendered as Markdown and as one self-contained HTML page."""

from __future__ import annotations

import base64
import html as html_lib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from sensorppo.util import printable


@dataclass(frozen=True)
class Block:
    """One piece of the report: kind h1/h2/h3/p (text), table (a DataFrame) or img (a PNG path)."""

    kind: str
    content: Any
    caption: str = ""


def md_text(text: Any) -> str:
    """``text`` safe to embed in Markdown: no raw HTML (``<`` ``>`` ``&`` as entities, so a run file's
    ``<script>`` or ``<img onerror=...>`` shows as text) and no control characters (escaped)."""
    return "\n".join(printable(line) for line in html_lib.escape(str(text), quote=False).split("\n"))


def _md_table(df: pd.DataFrame) -> str:
    def cell(v: Any) -> str:
        if v is None or (isinstance(v, float) and pd.isna(v)):
            return ""
        return md_text(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(md_text(c) for c in df.columns) + " |", "|" + "---|" * len(df.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


def render_markdown(blocks: Sequence[Block], out_dir: Path) -> str:
    """The report as Markdown; figures are linked relative to ``out_dir``."""
    parts = []
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            parts.append("#" * int(b.kind[1]) + " " + md_text(b.content))
        elif b.kind == "p":
            parts.append(md_text(b.content))
        elif b.kind == "table":
            parts.append(_md_table(b.content) if len(b.content) else "_(no rows)_")
        elif b.kind == "img":
            rel = Path(b.content).relative_to(out_dir).as_posix()
            parts.append(f"![{b.caption}]({rel})\n\n{b.caption} ([PDF]({Path(rel).with_suffix('.pdf')}))")
    return "\n\n".join(parts) + "\n"


_CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;font-size:13px;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;
padding:3px 6px;text-align:left}th{background:#f2f2f2}img{max-width:100%}figure{margin:1em 0 2em}
figcaption{font-size:13px;color:#555}h3{margin-top:1.5em}"""


def render_html(blocks: Sequence[Block], title: str) -> str:
    """The report as one self-contained HTML page: figures embedded as base64 PNG, tables as HTML."""
    esc = html_lib.escape
    parts = []
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            parts.append(f"<{b.kind}>{esc(b.content)}</{b.kind}>")
        elif b.kind == "p":
            parts.append(f"<p>{esc(b.content)}</p>")
        elif b.kind == "table":
            parts.append(b.content.to_html(index=False, na_rep="", border=0) if len(b.content)
                         else "<p><em>(no rows)</em></p>")
        elif b.kind == "img":
            data = base64.b64encode(Path(b.content).read_bytes()).decode("ascii")
            parts.append(f'<figure><img alt="{esc(b.caption)}" src="data:image/png;base64,{data}">'
                         f"<figcaption>{esc(b.caption)}</figcaption></figure>")
    body = "\n".join(parts)
    return (f'<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>{esc(title)}</title>'
            f"<style>{_CSS}</style></head><body>\n{body}\n</body></html>\n")
