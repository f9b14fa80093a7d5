"""The evaluation suite's self-contained HTML report.

:func:`write_study_report` draws a study's figures (plots.py) and writes ``report.html`` in its folder: what was
run (parameters, version, scenes, sigmas, seeds, executor, date), the verdict table, the aggregated table, the
figures with captions, the failed runs and the notes. :func:`write_index` writes one page for ``--study all`` with
a summary verdict table at the top and one section per study.

The page is one file a person can mail or open offline: images are embedded as base64 ``data:`` URIs, the CSS is
inline, there are no scripts and no external references. Every piece of text passes through ``html.escape``.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
from pathlib import Path

from microinspect import __version__
from microinspect.evaluation.plots import CAPTIONS, plot_study

_CSS = """
body { font-family: "DejaVu Sans", Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px;
       color: #222; line-height: 1.4; padding: 0 1em; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { margin-top: 2em; border-bottom: 1px solid #bbb; }
table { border-collapse: collapse; margin: .8em 0; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #f0f0f0; }
tr:nth-child(even) td { background: #fafafa; }
td.met { color: #0a0; font-weight: bold; }
td.missed { color: #c00; font-weight: bold; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1.2em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 13px; color: #444; margin-top: .3em; }
.muted { color: #777; }
pre { white-space: pre-wrap; font-size: 12px; background: #f6f6f6; padding: .4em; margin: 0; }
"""

_E = html.escape


def _fmt(value) -> str:
    """A table cell's text: numbers rounded, containers as compact JSON, None as an em dash."""
    if value is None:
        return "\u2014"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)) and all(isinstance(v, (str, int, float)) or v is None for v in value):
        return ", ".join(_fmt(v) for v in value) if value else "[]"
    if isinstance(value, (dict, list, tuple)):
        try:
            return json.dumps(value, default=str)
        except (TypeError, ValueError):
            return str(value)
    return str(value)


def _is_num(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _table(rows: list[dict], columns: list[str] | None = None) -> str:
    """An HTML table of dict rows; columns in first-seen order unless given."""
    if not rows:
        return '<p class="muted">no rows</p>'
    if columns is None:
        columns = []
        for r in rows:
            for k in r:
                if k not in columns:
                    columns.append(k)
    head = "".join(f"<th>{_E(str(c))}</th>" for c in columns)
    body = []
    for r in rows:
        cells = []
        for c in columns:
            v = r.get(c)
            cls = ' class="num"' if _is_num(v) else ""
            cells.append(f"<td{cls}>{_E(_fmt(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _verdict_table(verdicts: list[dict], study_name: str | None = None, wrap: bool = True) -> str:
    """The verdict table (``wrap``) or only its body rows (for the index's combined table)."""
    if not verdicts:
        if wrap:
            return '<p class="muted">no verdicts</p>'
        return (f'<tr><td>{_E(str(study_name))}</td><td colspan="4" class="muted">no verdicts</td></tr>')
    head = ("<th>study</th>" if study_name is not None else "") + "<th>verdict</th><th>goal</th><th>value</th>" \
        "<th>result</th>"
    body = []
    for v in verdicts:
        # the calibration tool's own records say passed/detail; the study records say met/value
        met = v.get("met", v.get("passed"))
        if "value" not in v and "detail" in v:
            v = {**v, "value": v["detail"]}
        cls, word = ("met", "met") if met is True else (("missed", "missed") if met is False else ("", "n/a"))
        if v.get("no_data"):  # the event never happened: no verdict, and why
            v, word = {**v, "value": v["no_data"]}, "no data"
        study_cell = f"<td>{_E(str(study_name))}</td>" if study_name is not None else ""
        body.append(f"<tr>{study_cell}<td>{_E(_fmt(v.get('name')))}</td><td>{_E(_fmt(v.get('goal')))}</td>"
                    f"<td class=\"num\">{_E(_fmt(v.get('value')))}</td><td class=\"{cls}\">{word}</td></tr>")
    if not wrap:
        return "".join(body)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _image_data_uri(path: Path) -> str | None:
    try:
        data = path.read_bytes()
    except OSError:
        return None
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _first(params: dict, *keys, default=None):
    """The first of ``keys`` present (not None) in ``params`` or in its ``options`` (studies.py nests the CLI
    options there)."""
    options = params.get("options") if isinstance(params.get("options"), dict) else {}
    for k in keys:
        for source in (params, options):
            if source.get(k) is not None:
                return source[k]
    return default


#: Params shown in the headline rows (or folded into them), not repeated below.
_HEADLINE = ("version", "microinspect_version", "scenes", "sigmas", "gps_noise_m", "seeds", "executor", "workers",
             "address", "date", "started", "options")
#: A param whose JSON is longer than this goes into a folded <details> block rather than a table cell.
_FOLD_CHARS = 300


def _run_params(study) -> tuple[list[dict], list[tuple[str, str]]]:
    """The 'what was run' table rows and the folded long params (name, JSON text)."""
    params = dict(getattr(study, "params", {}) or {})
    rows = list(getattr(study, "rows", []) or [])
    failed = sum(1 for r in rows if getattr(r, "error", None) or not getattr(r, "summary", None))
    executor = _first(params, "executor", default="\u2014")
    workers = _first(params, "workers")
    if workers is not None:
        executor = f"{executor} ({workers} workers)"
    address = _first(params, "address")
    if address:
        executor = f"{executor} at {address}"
    head = {
        "microinspect version": _first(params, "version", "microinspect_version", default=__version__),
        "scenes": _first(params, "scenes", default=sorted({str(r.scene) for r in rows}) or None),
        "GPS noise sigma (m)": _first(params, "sigmas", "gps_noise_m",
                                      default=sorted({float(r.gps_noise_m) for r in rows}) or None),
        "seeds": _first(params, "seeds", default=sorted({int(r.seed) for r in rows}) or None),
        "executor": executor,
        "date": _first(params, "date", "started",
                       default=_dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC (report)")),
        "runs": f"{len(rows)} ({failed} failed)",
    }
    if rows:
        head["run wall time, total (s)"] = round(sum(float(getattr(r, "wall_s", 0.0) or 0.0) for r in rows), 1)
    table = [{"parameter": k, "value": v} for k, v in head.items()]
    folded = []
    rest = {k: v for k, v in params.items() if k not in _HEADLINE}
    options = params.get("options") if isinstance(params.get("options"), dict) else {}
    rest.update({f"options.{k}": v for k, v in options.items() if k not in _HEADLINE})
    for k, v in rest.items():
        text = _fmt(v)
        if len(text) > _FOLD_CHARS:
            folded.append((k, json.dumps(v, indent=1, default=str) if isinstance(v, (dict, list)) else text))
        else:
            table.append({"parameter": k, "value": v})
    return table, folded


def _study_section(study, study_dir: Path, level: int = 2) -> str:
    """The body of one study's report (no <html> wrapper); figures are read from ``study_dir``."""
    h = f"h{level}"
    hs = f"h{level + 1}"
    name = str(getattr(study, "name", "") or "study")
    parts = [f'<section id="{_E(name)}">', f"<{h}>Study: {_E(name)}</{h}>"]
    parts.append(f"<{hs}>What was run</{hs}>")
    run_table, folded = _run_params(study)
    parts.append(_table(run_table, ["parameter", "value"]))
    for k, text in folded:
        # <details> folds without a script
        parts.append(f"<details><summary>{_E(k)}</summary><pre>{_E(text)}</pre></details>")
    parts.append(f"<{hs}>Verdicts</{hs}>")
    parts.append(_verdict_table(list(getattr(study, "verdicts", []) or [])))
    parts.append(f"<{hs}>Results</{hs}>")
    entries = [t for t in getattr(study, "table", []) or [] if isinstance(t, dict)]
    if not entries:
        parts.append('<p class="muted">no rows</p>')
    # a table may mix kinds of rows (the calibration study's per-method and per-sweep rows): one table per kind
    groups: dict[tuple, list[dict]] = {}
    for t in entries:
        groups.setdefault(tuple(t), []).append(t)
    for group in groups.values():
        parts.append(_table(group))
    parts.append(f"<{hs}>Figures</{hs}>")
    figures = dict(getattr(study, "figures", {}) or {})
    if not figures:
        parts.append('<p class="muted">no figures</p>')
    for fig_name, rel in figures.items():
        uri = _image_data_uri(study_dir / rel)
        caption = CAPTIONS.get(fig_name, fig_name)
        if uri is None:
            parts.append(f'<p class="muted">figure {_E(fig_name)} missing ({_E(str(rel))})</p>')
            continue
        parts.append(f'<figure><img alt="{_E(fig_name)}" src="{uri}">'
                     f"<figcaption><b>{_E(fig_name)}</b>: {_E(caption)}</figcaption></figure>")
    failed = [r for r in getattr(study, "rows", []) or [] if getattr(r, "error", None) or not getattr(r, "summary", None)]
    parts.append(f"<{hs}>Failed runs ({len(failed)})</{hs}>")
    if failed:
        body = "".join(f"<tr><td>{_E(str(r.key))}</td><td class=\"num\">{_E(str(r.seed))}</td>"
                       f"<td><pre>{_E(str(r.error or 'no summary'))}</pre></td></tr>" for r in failed)
        parts.append(f"<table><thead><tr><th>key</th><th>seed</th><th>error</th></tr></thead>"
                     f"<tbody>{body}</tbody></table>")
    else:
        parts.append('<p class="muted">none</p>')
    notes = list(getattr(study, "notes", []) or [])
    parts.append(f"<{hs}>Notes</{hs}>")
    if notes:
        parts.append("<ul>" + "".join(f"<li>{_E(str(n))}</li>" for n in notes) + "</ul>")
    else:
        parts.append('<p class="muted">none</p>')
    parts.append("</section>")
    return "\n".join(parts)


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{_E(title)}</title><style>{_CSS}</style></head><body>\n"
            f"<h1>{_E(title)}</h1>\n{body}\n"
            f'<p class="muted">microinspect {_E(__version__)}, written '
            f"{_E(_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M:%S UTC'))}</p>\n"
            f"</body></html>\n")


def write_study_report(study, study_dir) -> Path:
    """Draw the study's figures into ``study_dir`` (filling ``study.figures``) and write ``report.html`` there.

    Args:
        study: a StudyResult (results.py); rows may be empty or partly failed.
        study_dir: the study's folder; traces npz paths in rows are relative to it.
    Returns:
        The path of the written ``report.html``.
    """
    study_dir = Path(study_dir)
    study_dir.mkdir(parents=True, exist_ok=True)
    figures = plot_study(study, study_dir)
    if isinstance(getattr(study, "figures", None), dict):
        study.figures.update(figures)
    else:
        study.figures = figures
    name = str(getattr(study, "name", "") or "study")
    path = study_dir / "report.html"
    path.write_text(_page(f"microinspect evaluation: {name}", _study_section(study, study_dir)), encoding="utf-8")
    return path


def write_index(results: list, out_dir, study_dirs: dict | None = None) -> Path:
    """Write ``out_dir/report.html`` embedding every study (one section each) under a summary verdict table.

    Args:
        results: StudyResult objects; figures not yet drawn are drawn (as :func:`write_study_report` does).
        out_dir: the ``--out`` folder; each study's folder is ``out_dir/<name>`` unless ``study_dirs`` maps
            a study name to another folder.
    Returns:
        The path of the written ``report.html``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    study_dirs = dict(study_dirs or {})
    sections, summary, toc = [], [], []
    for study in results:
        name = str(getattr(study, "name", "") or "study")
        sdir = Path(study_dirs.get(name, out_dir / name))
        if not getattr(study, "figures", None):
            figures = plot_study(study, sdir)
            if isinstance(getattr(study, "figures", None), dict):
                study.figures.update(figures)
            else:
                study.figures = figures
        summary.append(_verdict_table(list(getattr(study, "verdicts", []) or []), study_name=name,
                                      wrap=False))
        toc.append(f'<li><a href="#{_E(name)}">{_E(name)}</a></li>')
        sections.append(_study_section(study, sdir))
    n_met = sum(1 for s in results for v in getattr(s, "verdicts", []) or [] if v.get("met", v.get("passed")) is True)
    n_all = sum(len(getattr(s, "verdicts", []) or []) for s in results)
    head = "<tr><th>study</th><th>verdict</th><th>goal</th><th>value</th><th>result</th></tr>"
    body = (f"<h2>Summary: {n_met} of {n_all} verdicts met</h2>\n"
            f"<table><thead>{head}</thead><tbody>{''.join(summary)}</tbody></table>"
            + f"\n<ul>{''.join(toc)}</ul>\n" + "\n".join(sections))
    path = out_dir / "report.html"
    path.write_text(_page("microinspect evaluation: all studies", body), encoding="utf-8")
    return path
