"""Reports: ``report.md`` (images as relative links) and ``report.html`` (the same, images inline).

A report is a title and a list of :class:`Section` (markdown text + figures). The demo and every
experiment write theirs with :func:`write_report`; the HTML is one self-contained file (every PNG
embedded as base64) that can be mailed or attached to a review.

Also here, shared by the demo and the experiments:

- :func:`read_scalars`: the scalars of a run's TensorBoard event files (what ``train/`` logs);
- :func:`plot_curves`: training / validation loss curves of one or several runs;
- :func:`markdown_table`: a list of rows -> a markdown table.
"""

from __future__ import annotations

import base64
import html
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from transfusionodom.fsutil import atomic_path, write_text

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass
class Section:
    """One part of a report: a heading, markdown text and figures ``(path, caption)``."""

    title: str
    markdown: str = ""
    images: list[tuple[Path, str]] = field(default_factory=list)


# --------------------------------------------------------------------------- tables


def fmt(v, spec: str = "{:.3f}") -> str:
    """A number for a table: ``n/a`` for None / NaN / inf, else ``spec``."""
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return "n/a"
    if isinstance(v, (int, float)):
        return spec.format(v)
    return str(v)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """Header + rows (cells already strings or numbers) -> a markdown table (numbers right-aligned)."""
    rows = [[c if isinstance(c, str) else fmt(c) for c in r] for r in rows]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(header))) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- training curves


def read_scalars(run_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` from every TensorBoard event file under ``run_dir``.

    Returns ``{}`` when there is none (a run that failed before logging).
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, list[tuple[int, float]]] = {}
    for ev in sorted(Path(run_dir).rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(ev), size_guidance={"scalars": 0})
        try:
            acc.Reload()
        except Exception:  # a truncated event file of a killed run: skip it
            continue
        for tag in acc.Tags().get("scalars", []):
            out.setdefault(tag, []).extend((int(e.step), float(e.value)) for e in acc.Scalars(tag))
    for tag in out:
        out[tag].sort()
    return out


def _pick(scalars: dict, *names: str) -> list[tuple[int, float]]:
    for n in names:
        if scalars.get(n):
            return scalars[n]
    return []


def loss_series(scalars: dict) -> tuple[list, list]:
    """(train per step, validation) curves of a run: eq. 19-21's NLL where it was logged, else the loss.

    With ``loss.nll_beta`` > 0 the objective's own value is weighted by stop-gradient sigma^2 terms
    and rises towards 0 while the model improves, so it is no learning curve."""
    return (_pick(scalars, "train/nll_step", "train/loss_step", "train/loss"),
            _pick(scalars, "val/nll", "val/nll_epoch", "val/loss", "val/loss_epoch"))


def plot_curves(runs: dict[str, dict[str, list[tuple[int, float]]]], path: str | Path, title: str,
                extra: Sequence[str] = ()) -> Path | None:
    """Train (per step) and validation (per epoch) loss of each run against optimiser steps.

    ``runs`` maps a label to :func:`read_scalars` output. ``extra`` names further tags
    (e.g. ``val/t_rel``) drawn in a second panel. Returns the PNG path, or None if nothing
    was logged.
    """
    from matplotlib.figure import Figure

    panels = 2 if extra else 1
    fig = Figure(figsize=(7 * panels, 4.2), layout="constrained")
    axs = fig.subplots(1, panels, squeeze=False)[0]
    drawn = 0
    for k, (label, sc) in enumerate(runs.items()):
        c = f"C{k % 10}"
        tr, va = loss_series(sc)
        if tr:
            s, v = zip(*tr)
            axs[0].plot(s, v, color=c, lw=0.8, alpha=0.45)
            axs[0].plot(s, _smooth(v), color=c, lw=1.6, label=f"{label} train")
            drawn += 1
        if va:
            s, v = zip(*va)
            axs[0].plot(s, v, "o--", color=c, lw=1.4, ms=4, label=f"{label} val")
            drawn += 1
        for tag in extra:
            if sc.get(tag):
                s, v = zip(*sc[tag])
                axs[1].plot(s, v, "o-", color=c, ms=3, label=f"{label} {tag}")
    if not drawn:
        return None
    axs[0].set(xlabel="optimiser step", ylabel="NLL of eq. 19-21 (multi-task loss)", title=title)
    axs[0].grid(alpha=0.3)
    axs[0].legend(fontsize=7)
    if extra:
        axs[1].set(xlabel="optimiser step", title=", ".join(extra))
        axs[1].grid(alpha=0.3)
        if axs[1].get_legend_handles_labels()[0]:
            axs[1].legend(fontsize=7)
        else:
            axs[1].text(0.5, 0.5, "not logged", ha="center",
                        va="center", transform=axs[1].transAxes, color="0.4")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    return path


def _smooth(v, k: int = 9):
    import numpy as np

    v = np.asarray(v, dtype=float)
    return v if len(v) < k else running_mean(v, k)


def running_mean(v, k: int):
    """Centred running mean over ``k`` samples (shorter at the ends), same length as ``v``."""
    import numpy as np

    v = np.asarray(v, dtype=float)
    if len(v) == 0:
        return v
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(len(v))
    lo, hi = np.maximum(i - k // 2, 0), np.minimum(i + k // 2 + 1, len(v))
    return (c[hi] - c[lo]) / (hi - lo)


# --------------------------------------------------------------------------- writing


def _rel(path: Path, base: Path) -> str:
    try:
        return path.resolve().relative_to(base.resolve()).as_posix()
    except ValueError:
        return path.resolve().as_posix()


def to_markdown(title: str, sections: Sequence[Section], base: Path, intro: str = "") -> str:
    parts = [f"# {title}", ""]
    if intro:
        parts += [intro.strip(), ""]
    for s in sections:
        parts += [f"## {s.title}", ""]
        if s.markdown:
            parts += [s.markdown.strip(), ""]
        for p, cap in s.images:
            if Path(p).is_file():
                parts += [f"![{cap}]({_rel(Path(p), base)})", "", f"*{cap}*", ""]
    return "\n".join(parts) + "\n"


_IMG = re.compile(r'<img alt="([^"]*)" src="([^"]+)"\s*/?>')


def _md_to_html(text: str) -> str:
    try:
        import markdown
    except ImportError:  # not declared: it comes with tensorboard; plain text otherwise
        return f"<pre>{html.escape(text)}</pre>"
    return markdown.markdown(text, extensions=["tables", "fenced_code"])


def to_html(md: str, base: Path, title: str) -> str:
    """The markdown report as one HTML page, every local PNG inlined as a base64 data URI."""
    body = _md_to_html(md)

    def inline(m: re.Match) -> str:
        alt, src = m.group(1), m.group(2)
        p = Path(src) if Path(src).is_absolute() else base / src
        if p.is_file():
            data = base64.b64encode(p.read_bytes()).decode("ascii")
            return f'<img alt="{alt}" src="data:image/png;base64,{data}"/>'
        return m.group(0)

    body = _IMG.sub(inline, body)
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;line-height:1.4}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px}"
             "th{background:#eee}td{text-align:right}td:first-child{text-align:left}"
             "img{max-width:100%;border:1px solid #ddd}code{background:#f4f4f4}")
    return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>\n{body}\n</body></html>\n")


def write_report(out_dir: str | Path, title: str, sections: Sequence[Section], intro: str = "",
                 stem: str = "report") -> tuple[Path, Path]:
    """Write ``out_dir/<stem>.md`` and ``out_dir/<stem>.html`` (atomically); return both paths."""
    out_dir = Path(out_dir)
    md = to_markdown(title, sections, out_dir, intro)
    md_path = write_text(out_dir / f"{stem}.md", md)
    html_path = write_text(out_dir / f"{stem}.html", to_html(md, out_dir, title))
    return md_path, html_path


def is_png(path: str | Path) -> bool:
    """True for a non-empty file that starts with the PNG signature."""
    p = Path(path)
    return p.is_file() and p.stat().st_size > len(PNG_MAGIC) and p.read_bytes()[:8] == PNG_MAGIC
