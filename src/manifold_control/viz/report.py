"""The report of a run or sweep directory: one self-contained ``DIR/report.html``.

Everything the page needs is inside it: the figures and animations as ``data:`` URIs, the
styles, and a few lines of script that sort the tables. A content-security policy forbids
every other source, so the page opens from a ``file://`` URL, offline, with nothing beside
it. The sections appear when the directory has their data, and keys this module does not
know are shown generically, so new experiments and new summary keys need no change here:

* **headline**: the paper's claims against this run's numbers (Erez & Smart 2007,
  Sec. IV), built from the summary keys that are present;
* **figures**: every PNG and GIF of the directory, the summary's own order first;
* **rings**: a sortable table of the rings (incline, 10 s margins, Floquet multipliers,
  the criterion J, speed, relocation error of Sec. III-B.3);
* **success rates** over random terrains, one column per kind of terrain (every
  ``*_stats`` key of the summary);
* **MFPT** (``summary["mfpt"]``) and the **sweep** (``DIR/sweep.json``: one row per seed);
* **other results**: every remaining summary key;
* **configuration** and **wall time** per phase.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple

from manifold_control.errors import InputError

REPORT_NAME = "report.html"

#: what the paper states for each claim (Sec. IV-A compass gait, Sec. IV-B RABBIT); a
#: claim the paper gives no number for shows a dash
PAPER = {
    "compass": {
        "coverage": "−0.14 … +0.0025",
        "showcase": "crosses 0 → −0.15 → 0, blind",
        "iterations": "10 downhill, 10 uphill",
    },
    "rabbit": {
        "coverage": "lower and upper margins both rise",
        "showcase": "crosses −0.05 … +0.15, blind",
        "iterations": "20, stability never lost",
        "cost_ratio": "1% worse",
        "hzd": "≥ 0.2 rad downhill, no uphill",
        "composite": "3 iterations",
    },
}

#: summary keys rendered by a dedicated section (the rest go to "other results")
_CONSUMED = {"experiment", "config", "rings", "iterations", "coverage", "paper_coverage",
             "covers_paper_range", "rough_terrain", "figures", "wall_s", "mfpt", "headline"}

_STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:0 auto;max-width:72rem;
padding:1rem 2rem;color:#1d2330;line-height:1.45}
h1{margin-bottom:.2rem}h2{border-bottom:2px solid #d7dce5;padding-bottom:.2rem;margin-top:2.2rem}
nav{background:#f3f5f9;border:1px solid #d7dce5;border-radius:6px;padding:.4rem 1rem}
nav ol{margin:.3rem 0;padding-left:1.4rem;columns:2}
table{border-collapse:collapse;margin:.6rem 0;font-size:.92rem}
th,td{border:1px solid #d7dce5;padding:.25rem .55rem;text-align:left;vertical-align:top}
th{background:#eef1f6}td.num{text-align:right;font-variant-numeric:tabular-nums}
table.sortable th{cursor:pointer;user-select:none}
table.sortable th[aria-sort=ascending]::after{content:" ▲"}
table.sortable th[aria-sort=descending]::after{content:" ▼"}
figure{margin:1rem 0}figure img{max-width:100%;border:1px solid #d7dce5}
figcaption{font-size:.9rem;color:#4a5468}
.bar{background:#5b8def;height:.7rem;display:inline-block;vertical-align:middle}
.wide{overflow-x:auto}.top{font-size:.8rem}.muted{color:#6a7386}
"""

_SCRIPT = """
(function () {
  function key(row, col) {
    var cell = row.cells[col];
    var raw = cell.hasAttribute("data-sort") ? cell.getAttribute("data-sort") : cell.textContent;
    var n = parseFloat(raw);
    return raw === "" ? null : (isNaN(n) ? raw : n);
  }
  function compare(a, b) {
    if (a === b) { return 0; }
    if (a === null) { return 1; }
    if (b === null) { return -1; }
    if (typeof a !== typeof b) { return typeof a === "number" ? -1 : 1; }
    return a < b ? -1 : 1;
  }
  document.querySelectorAll("table.sortable").forEach(function (table) {
    table.querySelectorAll("thead th").forEach(function (th) {
      th.addEventListener("click", function () {
        var asc = th.getAttribute("aria-sort") !== "ascending";
        table.querySelectorAll("thead th").forEach(function (h) {
          h.removeAttribute("aria-sort");
        });
        th.setAttribute("aria-sort", asc ? "ascending" : "descending");
        var body = table.tBodies[0];
        var rows = Array.prototype.slice.call(body.rows);
        rows.sort(function (x, y) {
          var c = compare(key(x, th.cellIndex), key(y, th.cellIndex));
          return asc ? c : -c;
        });
        rows.forEach(function (r) { body.appendChild(r); });
      });
    });
  });
})();
"""

_CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
        "script-src 'unsafe-inline'")


class Claim(NamedTuple):
    """One row of the headline table; ``key`` is the dotted summary path of the number
    shown (``None`` when the row shows no single number)."""

    claim: str
    paper: str
    here: str
    key: str | None = None
    value: Any = None


# --- small formatters --------------------------------------------------------------------
def _esc(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _num(v: Any, fmt: str = ".6g") -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format(v, fmt) if math.isfinite(v) else str(v)
    return str(v)


def _inc(v: float | None) -> str:
    """An incline in rad."""
    return "—" if v is None else f"{v:+.4f}"


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.0f}%"


def _get(data: Any, path: str) -> Any:
    """``data["a"]["b"]`` for ``path = "a.b"``; ``None`` where a key is missing."""
    for part in path.split("."):
        if not isinstance(data, dict) or part not in data:
            return None
        data = data[part]
    return data


def _table(header: list[str], rows: Iterable[list[tuple[str, Any]]], *, sortable: bool = False,
           table_id: str | None = None) -> str:
    """An HTML table; each cell is ``(html, sort_key)`` (sort key ``None``: none)."""
    out = ['<div class="wide">', f'<table{f" id={_esc(table_id)!r}" if table_id else ""}'
           f'{" class=sortable" if sortable else ""}>',
           "<thead><tr>" + "".join(f"<th>{_esc(h)}</th>" for h in header) + "</tr></thead>",
           "<tbody>"]
    for row in rows:
        cells = []
        for content, sort in row:
            if sort is None:
                cells.append(f"<td>{content}</td>")
            else:
                number = isinstance(sort, (int, float)) and not isinstance(sort, bool)
                cells.append(f'<td{" class=num" if number else ""} '
                             f'data-sort="{_esc(sort)}">{content}</td>')
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table></div>")
    return "\n".join(out)


def _cell(v: Any) -> tuple[str, Any]:
    """A cell for a scalar: its text and its numeric sort key ("" when missing)."""
    if v is None:
        return "—", ""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return _esc(_num(v)), v
    return _esc(_num(v)), str(v)


def generic(value: Any, depth: int = 0) -> str:
    """Any JSON value as HTML: scalars as text, lists of scalars joined, mappings and lists
    of mappings as tables (nested up to three levels, deeper as JSON text)."""
    if isinstance(value, dict):
        if not value:
            return '<span class="muted">(empty)</span>'
        if depth >= 3:
            return f"<code>{_esc(json.dumps(value))}</code>"
        if all(isinstance(v, dict) and not any(isinstance(x, (dict, list)) for x in v.values())
               for v in value.values()):
            cols = list(dict.fromkeys(k for v in value.values() for k in v))
            return _table([""] + cols, ([(_esc(name), str(name))] + [
                _generic_cell(row.get(c), depth) for c in cols]
                for name, row in value.items()), sortable=True)
        return _table(["key", "value"], ([(_esc(k), None), (generic(v, depth + 1), None)]
                                         for k, v in value.items()))
    if isinstance(value, list):
        if value and all(isinstance(v, dict) for v in value):
            cols = list(dict.fromkeys(k for v in value for k in v))
            return _table(cols, ([_generic_cell(row.get(c), depth) for c in cols]
                                 for row in value), sortable=True)
        shown = ", ".join(generic(v, depth + 1) for v in value[:12])
        return f"[{shown}{', …' if len(value) > 12 else ''}]"
    return _esc(_num(value))


def _generic_cell(v: Any, depth: int) -> tuple[str, Any]:
    if isinstance(v, (dict, list)):
        return generic(v, depth + 1), None
    return _cell(v)


# --- reading the directory ----------------------------------------------------------------
def _read_json(path: str) -> dict | None:
    if not os.path.exists(path):
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path} is not readable JSON: {exc}") from None
    if not isinstance(data, dict):
        raise InputError(f"{path} does not hold a JSON object")
    return data


def _ring_info(run_dir: str, row: dict) -> dict:
    """The ``info`` metadata of a ring's controller file (empty when it cannot be read)."""
    from manifold_control.control import files

    path = os.path.join(run_dir, row.get("file") or f"rings/{row.get('name')}.npz")
    if not os.path.isfile(path):
        return {}
    try:
        return files.load_controller(path).metadata.get("info", {})
    except InputError:
        return {}


# --- sections -----------------------------------------------------------------------------
def _stats_kinds(summary: dict) -> dict[str, tuple[str, dict]]:
    """Every ``*_stats`` mapping (controller -> ``{success_rate, n, outcomes}``) of the
    summary: ``{readable kind: (key, stats)}``."""
    names = {"rough_terrain_stats": "random round trips"
             if summary.get("rough_terrain_descent_stats") else "random rough terrains",
             "rough_terrain_descent_stats": "random descents"}
    kinds = {}
    for key, value in summary.items():
        if key.endswith("_stats") and isinstance(value, dict) and value and all(
                isinstance(v, dict) and "success_rate" in v for v in value.values()):
            kinds[names.get(key, key[: -len("_stats")].replace("_", " "))] = (key, value)
    return kinds


def headline(summary: dict, trials: dict | None = None) -> list[Claim]:
    """The headline rows for the keys present in ``summary`` (``summary["headline"]``, a
    list of ``{claim, paper, here}``, is appended as it is)."""
    paper = PAPER.get(summary.get("experiment"), {})
    rows: list[Claim] = []
    cov = summary.get("coverage")
    if isinstance(cov, list) and len(cov) == 2:
        pc = summary.get("paper_coverage")
        rows.append(Claim("range covered by the rings' 10 s margins (rad)",
                          f"{_inc(pc[0])} … {_inc(pc[1])}" if pc else paper.get("coverage", "—"),
                          f"{_inc(cov[0])} … {_inc(cov[1])}", "coverage", cov))
    hzd = _get(summary, "hzd.margins")
    if isinstance(hzd, dict):
        rows.append(Claim("HZD controller's 10 s margins (rad)", paper.get("hzd", "—"),
                          f"{_inc(hzd.get('lower'))} … {_inc(hzd.get('upper'))}"))
    ratio = _get(summary, "initial_ring.cost_ratio_to_hzd")
    if isinstance(ratio, (int, float)):
        rows.append(Claim("initial ring against HZD: criterion J", paper.get("cost_ratio", "—"),
                          f"{abs(100 * (ratio - 1)):.2f}% "
                          f"{'worse' if ratio > 1 else 'better'}", "initial_ring.cost_ratio_to_hzd",
                          ratio))
    ring_rows = _ring_rows(summary)
    if ring_rows:
        iters = [r.get("iteration") for r in ring_rows if isinstance(r.get("iteration"), int)]
        stopped = {k: v for k, v in (summary.get("branches_stopped") or {}).items() if v}
        if summary.get("shaping_stopped"):
            stopped["shaping"] = summary["shaping_stopped"]
        here = f"{len(ring_rows)} rings" + (f", iterations up to {max(iters)}" if iters else "")
        here += "; stopped: " + "; ".join(f"{k}: {v}" for k, v in stopped.items()) \
            if stopped else ""
        rows.append(Claim("shaping", paper.get("iterations", "—"), here))
    comp = summary.get("composite")
    if isinstance(comp, dict) and comp.get("n_pe") is not None:
        rings = comp.get("rings")
        what = ", ".join(map(str, rings)) if isinstance(rings, list) else f"{rings} rings"
        if comp.get("dropped"):
            what += f" (dropped on validation terrains: {', '.join(comp['dropped'])})"
        rows.append(Claim("composite", paper.get("composite", "the union of the rings"),
                          f"{what} ({comp['n_pe']} PEs)", "composite.n_pe", comp["n_pe"]))
    show = summary.get("rough_terrain")
    if isinstance(show, dict) and "outcome" in show:
        seed = show.get("seed")
        here = f"{show['outcome']} after {show.get('steps')} steps"
        if show.get("distance") is not None:
            here += f", {show['distance']:.1f} m"
            if show.get("terrain_length") is not None:
                here += f" over a {show['terrain_length']:.1f} m terrain"
        rows.append(Claim("composite on the paper's rough terrain"
                          + (f" (terrain seed {seed})" if seed is not None else ""),
                          paper.get("showcase", "—"), here, "rough_terrain.steps",
                          show.get("steps")))
    seeds = ""
    t = (trials or {}).get("terrains") or {}
    if t.get("n") and t.get("first_seed") is not None:
        seeds = f", terrain seeds {t['first_seed']}–{t['first_seed'] + t['n'] - 1}"
    for kind, (key, stats) in _stats_kinds(summary).items():
        cs = stats.get("composite")
        if cs is not None:
            rows.append(Claim(f"composite over {cs.get('n', '?')} {kind}{seeds}", "—",
                              _pct(cs["success_rate"]), f"{key}.composite.success_rate",
                              cs["success_rate"]))
        singles = {n: s["success_rate"] for n, s in stats.items() if n != "composite"}
        if singles:
            best = max(singles, key=lambda n: singles[n])
            rows.append(Claim(f"best single controller over the same {kind}", "—",
                              f"{_pct(singles[best])} ({best})"))
    total = _get(summary, "wall_s.total")
    if isinstance(total, (int, float)):
        rows.append(Claim("wall time", "—", f"{total:.0f} s", "wall_s.total", total))
    for extra in summary.get("headline") or []:
        if isinstance(extra, dict):
            rows.append(Claim(str(extra.get("claim", "")), str(extra.get("paper", "—")),
                              str(extra.get("here", "")), extra.get("key"), extra.get("value")))
    return rows


def _headline_html(rows: list[Claim]) -> str:
    body = []
    for c in rows:
        attrs = ""
        if c.key is not None:
            attrs = f' data-key="{_esc(c.key)}" data-value="{_esc(json.dumps(c.value))}"'
        body.append(f"<tr><td>{_esc(c.claim)}</td><td>{_esc(c.paper)}</td>"
                    f"<td{attrs}><strong>{_esc(c.here)}</strong></td></tr>")
    return ('<table id="headline-table"><thead><tr><th>claim</th><th>paper</th><th>here</th>'
            "</tr></thead><tbody>" + "\n".join(body) + "</tbody></table>")


def _ring_rows(summary: dict) -> list[dict]:
    for key in ("rings", "iterations"):
        rows = summary.get(key)
        if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
            return rows
    return []


def _rings_html(run_dir: str, rows: list[dict]) -> str:
    header = ["ring", "iteration", "incline (rad)", "lower margin (rad)", "upper margin (rad)",
              "margin width (rad)", "max |multiplier|", "stable", "J", "speed (m/s)",
              "relocation error (rel. rms)"]

    def cells(r: dict) -> list[tuple[str, Any]]:
        m = r.get("margins") or {}
        lo, hi = m.get("lower"), m.get("upper")
        mult = r.get("multipliers")
        reloc = r.get("relocation_rel_rms")
        if reloc is None:
            reloc = _ring_info(run_dir, r).get("relocation_rel_rms")
        width = hi - lo if lo is not None and hi is not None else None
        return [(_esc(r.get("name", "")), str(r.get("name", ""))), _cell(r.get("iteration")),
                (_inc(r.get("incline")), _sort(r.get("incline"))),
                (_inc(lo) if lo is not None else f"— ({_esc(m.get('lower_outcome', ''))})",
                 _sort(lo)),
                (_inc(hi), _sort(hi)), (_num(width, ".4f"), _sort(width)),
                _cell(max(mult) if mult else None), _cell(r.get("stable")),
                (_num(r.get("cost"), ".4g"), _sort(r.get("cost"))),
                (_num(r.get("speed"), ".3f"), _sort(r.get("speed"))),
                (_num(reloc, ".2e"), _sort(reloc))]

    return ('<p class="muted">Click a column\'s heading to sort by it. Margins: the lowest '
            "and highest incline on which the ring walks 10 s (the paper's test); J = "
            "(1/step length) ∫uᵀu dt over one stride; relocation error: the relative rms "
            "action error of the relocated manifold (Sec. III-B.3).</p>"
            + _table(header, (cells(r) for r in rows), sortable=True, table_id="rings-table"))


def _sort(v: Any) -> Any:
    return "" if v is None else v


def _success_html(summary: dict) -> str:
    kinds = {kind: stats for kind, (_, stats) in _stats_kinds(summary).items()}
    if not kinds:
        return ""
    names = list(dict.fromkeys(n for v in kinds.values() for n in v))
    header = ["controller"] + [f"{k} (n = {next(iter(v.values())).get('n', '?')})"
                               for k, v in kinds.items()]

    def cells(name: str) -> list[tuple[str, Any]]:
        out = [(_esc(name), name)]
        for stats in kinds.values():
            s = stats.get(name)
            if s is None:
                out.append(("—", ""))
                continue
            outcomes = s.get("outcomes") or {}
            note = ", ".join(f"{k} {v}" for k, v in outcomes.items())
            out.append((f"{_pct(s['success_rate'])}"
                        + (f' <span class="muted">({_esc(note)})</span>' if note else ""),
                        s["success_rate"]))
        return out

    return _table(header, (cells(n) for n in names), sortable=True, table_id="success-table")


def _flatten(data: Any, prefix: str = "") -> list[tuple[str, Any]]:
    if isinstance(data, dict) and data:
        return [kv for k, v in data.items() for kv in _flatten(v, f"{prefix}{k}.")]
    return [(prefix.rstrip("."), data)]


def _config_html(config: dict) -> str:
    return _table(["option", "value"], ([(_esc(k), None), (_esc(json.dumps(v)), None)]
                                        for k, v in _flatten(config)))


def _wall_html(wall: dict) -> str:
    phases = {k: v for k, v in wall.items() if isinstance(v, (int, float)) and k != "total"}
    total = wall.get("total") if isinstance(wall.get("total"), (int, float)) else sum(
        phases.values())
    rows = [[(_esc(k), k), (f"{v:.1f}", v),
             (f'<span class="bar" style="width:{300 * v / total:.0f}px"></span> '
              f"{100 * v / total:.0f}%" if total else "", None)]
            for k, v in phases.items()]
    rows.append([("<strong>total</strong>", "~"), (f"<strong>{total:.1f}</strong>", total),
                 ("", None)])
    return _table(["phase", "seconds", "share"], rows, table_id="wall-table")


def _caption(name: str) -> str:
    stem = os.path.splitext(name)[0]
    head, _, rest = stem.partition("_")
    if head.startswith("fig") and head[3:].isdigit():
        return f"Fig. {head[3:]} of the paper: {rest.replace('_', ' ')}"
    return stem.replace("_", " ")


def _images(run_dir: str, order: Iterable[str]) -> list[str]:
    found = sorted(f for f in os.listdir(run_dir)
                   if f.lower().endswith((".png", ".gif")) and not f.startswith("."))
    first = [f for f in order if f in found]
    return first + [f for f in found if f not in first]


def _figures_html(run_dir: str, names: list[str]) -> str:
    out = []
    for name in names:
        with open(os.path.join(run_dir, name), "rb") as fh:
            data = base64.b64encode(fh.read()).decode("ascii")
        mime = "image/gif" if name.lower().endswith(".gif") else "image/png"
        out.append(f'<figure id="figure-{_esc(os.path.splitext(name)[0])}">'
                   f'<img src="data:{mime};base64,{data}" alt="{_esc(_caption(name))}">'
                   f"<figcaption>{_esc(_caption(name))} (<code>{_esc(name)}</code>)"
                   "</figcaption></figure>")
    return "\n".join(out)


def _sweep_html(sweep: dict) -> str:
    parts = []
    for key in ("per_seed", "seeds", "runs"):
        if isinstance(sweep.get(key), (list, dict)) and sweep[key]:
            parts.append(f"<h3>per seed</h3>{generic(sweep[key])}")
            rest = {k: v for k, v in sweep.items() if k != key}
            break
    else:
        rest = sweep
    if rest:
        parts.append(f"<h3>statistics</h3>{generic(rest)}")
    return "\n".join(parts)


def render(run_dir: str, summary: dict | None, sweep: dict | None = None,
           trials: dict | None = None, held_out: dict | None = None) -> str:
    """The report's HTML for a directory's ``summary.json`` and/or ``sweep.json`` (and
    ``mfpt_held_out.json``, where ``mfpt-held-out`` wrote one)."""
    summary = summary or {}
    sections: list[tuple[str, str, str]] = []

    def add(anchor: str, title: str, body: Callable[[], str]) -> None:
        content = body()
        if content:
            sections.append((anchor, title, content))

    rows = headline(summary, trials) if summary else []
    add("headline", "Headline: the paper against this run",
        lambda: _headline_html(rows) if rows else "")
    add("sweep", "Sweep over seeds", lambda: _sweep_html(sweep) if sweep else "")
    images = _images(run_dir, summary.get("figures") or (sweep or {}).get("figures") or [])
    add("figures", "Figures", lambda: _figures_html(run_dir, images) if images else "")
    ring_rows = _ring_rows(summary)
    add("rings", "Rings", lambda: _rings_html(run_dir, ring_rows) if ring_rows else "")
    add("success", "Success over random terrains", lambda: _success_html(summary))
    add("mfpt", "Mean first-passage time",
        lambda: generic(summary["mfpt"]) if summary.get("mfpt") is not None else "")
    add("mfpt-held-out", "MFPT ratio on held-out terrain draws",
        lambda: generic(held_out) if held_out else "")
    other = {k: v for k, v in summary.items()
             if k not in _CONSUMED and not k.endswith("_stats") and v is not None}
    add("other", "Other results", lambda: _table(
        ["key", "value"], ([(_esc(k), None), (generic(v, 1), None)] for k, v in other.items()))
        if other else "")
    add("config", "Configuration", lambda: _config_html(summary["config"])
        if isinstance(summary.get("config"), dict) else "")
    add("wall", "Wall time per phase", lambda: _wall_html(summary["wall_s"])
        if isinstance(summary.get("wall_s"), dict) else "")

    experiment = summary.get("experiment") or ("sweep" if sweep else "run")
    title = f"manifold-control: {experiment} — {os.path.basename(os.path.abspath(run_dir))}"
    toc = "".join(f'<li><a href="#{a}">{_esc(t)}</a></li>' for a, t, _ in sections)
    body = "\n".join(f'<section id="{a}"><h2>{_esc(t)}</h2>\n{c}\n'
                     '<p class="top"><a href="#toc">back to contents</a></p></section>'
                     for a, t, c in sections)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<link rel="icon" href="data:,"><title>{_esc(title)}</title>'
            f"<style>{_STYLE}</style></head><body>\n"
            f"<h1>{_esc(title)}</h1>\n<p class=\"muted\">Erez &amp; Smart (IROS 2007), "
            "Bipedal Walking on Rough Terrain Using Manifold Control: the numbers of this "
            "run directory.</p>\n"
            f'<nav id="toc"><strong>Contents</strong><ol>{toc}</ol></nav>\n{body}\n'
            f"<script>{_SCRIPT}</script></body></html>\n")


def write_report(run_dir: str | os.PathLike) -> str:
    """Write ``run_dir/report.html`` (atomically) for a run directory (``summary.json``) or a
    sweep directory (``sweep.json``); returns its path. A directory with neither raises
    :class:`~manifold_control.errors.InputError`."""
    run_dir = os.fspath(run_dir)
    if not os.path.isdir(run_dir):
        raise InputError(f"not a directory: {run_dir}")
    summary = _read_json(os.path.join(run_dir, "summary.json"))
    sweep = _read_json(os.path.join(run_dir, "sweep.json"))
    if summary is None and sweep is None:
        raise InputError(f"{run_dir} holds neither summary.json nor sweep.json: not a run or "
                         "sweep directory (or the run has not finished)")
    trials = _read_json(os.path.join(run_dir, "trials.json"))
    page = render(run_dir, summary, sweep, trials,
                  _read_json(os.path.join(run_dir, "mfpt_held_out.json")))
    path = os.path.join(run_dir, REPORT_NAME)
    fd, tmp = tempfile.mkstemp(dir=run_dir, prefix=".tmp-", suffix=".html")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(page)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
