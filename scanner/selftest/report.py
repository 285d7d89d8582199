"""HTML report of one self-test run, with PNG figures (matplotlib, no GUI backend).

Layout of a report folder (one per run)::

    <report_dir>/<serial>-<run id>/index.html     the page (opens in any browser, no tool needed)
    <report_dir>/<serial>-<run id>/result.json    the run's JSON (SelftestResult.to_dict())
    <report_dir>/<serial>-<run id>/*.png          figures referenced by the page

The page embeds the same JSON in ``<script type="application/json" id="selftest-result">`` so a
reader (or a test) can check the page against the JSON.  Figures: error maps on each artefact
(residual of each point to its least-squares fit, per position), residual histograms, the
fringe-contrast map of both cameras with dim regions outlined, the frame brightness profile
used by the sync check, and the map of pixels that should have decoded but did not.
"""

from __future__ import annotations

import html
import json
import logging
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from scanner.selftest.result import SelftestResult

__all__ = ["read_report", "self_contained_html", "write_report"]

log = logging.getLogger("scanner.selftest.report")

_STATUS_COLOUR = {"pass": "#1a7f37", "fail": "#cf222e", "error": "#9a6700", "skipped": "#6e7781"}


def _save(fig: Figure, path: Path) -> str:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=90)
    return path.name


def _fig_error_maps(kind: str, results: list[Any], out: Path) -> str | None:
    res = [r for r in results if r.points is not None and len(r.points)]
    if not res:
        return None
    n = len(res)
    fig = Figure(figsize=(4.2 * n, 3.8), layout="constrained")
    vmax = max(float(np.percentile(np.abs(r.residuals), 99.5)) for r in res) or 1e-3
    for i, r in enumerate(res):
        ax = fig.add_subplot(1, n, i + 1)
        p = r.points
        order = np.argsort(np.abs(r.residuals))
        sc = ax.scatter(p[order, 0], p[order, 1], c=r.residuals[order], s=1.0, cmap="coolwarm",
                        vmin=-vmax, vmax=vmax, rasterized=True, linewidths=0)
        ax.set_aspect("equal")
        ax.invert_yaxis()
        figs = ", ".join(f"{k}={v:+.3f}" for k, v in r.figures.items())
        where = f"{kind.replace('_', ' ')} at {r.position.get('distance_mm', 0):g} mm"
        ax.set_title(f"{where}\n{figs} mm", fontsize=9)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    fig.colorbar(sc, ax=fig.axes, label="residual to LS fit (mm)", shrink=0.9)
    return _save(fig, out / f"error_map_{kind}.png")


def _fig_histograms(metrology: dict[str, list[Any]], out: Path) -> str | None:
    kinds = [k for k in ("sphere", "ball_bar", "plane") if metrology.get(k)]
    if not kinds:
        return None
    fig = Figure(figsize=(4.2 * len(kinds), 3.2), layout="constrained")
    for i, k in enumerate(kinds):
        ax = fig.add_subplot(1, len(kinds), i + 1)
        for r in metrology[k]:
            if r.residuals is None or not len(r.residuals):
                continue
            ax.hist(r.residuals * 1000.0, bins=80, histtype="step",
                    label=f"{r.position.get('distance_mm', 0):g} mm")
        ax.set_title(f"{k.replace('_', ' ')}: residuals", fontsize=9)
        ax.set_xlabel("residual (um)")
        ax.set_ylabel("points")
        ax.legend(fontsize=7)
    return _save(fig, out / "residual_histograms.png")


def _fig_modulation(maps: dict[str, Any], zones: dict[str, Any] | None, out: Path) -> str | None:
    if not maps:
        return None
    fig = Figure(figsize=(10, 3.6), layout="constrained")
    im = None
    for i, cam in enumerate(("left", "right")):
        m = maps.get(cam)
        if m is None:
            continue
        ax = fig.add_subplot(1, 2, i + 1)
        c = np.where(m.lit, m.contrast, np.nan)
        im = ax.imshow(c, cmap="viridis", vmin=0.0, vmax=0.8, interpolation="nearest")
        if zones and cam in zones:
            for r in zones[cam].regions[:20]:
                ax.add_patch(_rect(r))
        ax.set_title(f"{cam} camera: fringe contrast (median {m.median_contrast():.2f})", fontsize=9)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
    if im is not None:
        fig.colorbar(im, ax=fig.axes, label="fringe amplitude / (white - black)", shrink=0.9)
    return _save(fig, out / "modulation_map.png")


def _rect(r: dict[str, Any]) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((r["u0"] - 3, r["v0"] - 3), r["width_px"] + 6, r["height_px"] + 6, fill=False,
                     edgecolor="red", linewidth=1.2)


def _fig_sync(sync: dict[str, Any], out: Path) -> str | None:
    if not sync:
        return None
    fig = Figure(figsize=(8, 3), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    exp = None
    for cam, d in sync.items():
        lv = d.get("levels") or []
        ax.plot(range(len(lv)), lv, marker="o", label=f"{cam} measured")
        exp = d.get("expected")
    if exp:
        ax.plot(range(len(exp)), exp, "k--", label="expected from the sequence")
    ax.set_xlabel("frame index")
    ax.set_ylabel("relative brightness")
    ax.set_title("pattern/trigger sync: frame brightness vs. projected pattern", fontsize=9)
    ax.legend(fontsize=7)
    return _save(fig, out / "trigger_sync.png")


def _fig_missing(missing: np.ndarray | None, out: Path) -> str | None:
    if missing is None:
        return None
    fig = Figure(figsize=(5.5, 3.6), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(missing, cmap="Reds", interpolation="nearest")
    ax.set_title(f"decode coverage: {int(missing.sum())} expected pixels not decoded", fontsize=9)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    return _save(fig, out / "coverage_missing.png")


def _fmt_value(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)[:64] or "unit"


def write_report(result: SelftestResult, report_dir: str | os.PathLike[str]) -> Path:
    """Write the run's report folder (atomically) and return the path of its ``index.html``."""
    base = Path(report_dir)
    base.mkdir(parents=True, exist_ok=True)
    name = f"{_safe(str(result.unit.get('serial') or 'unit'))}-{result.run_id}"
    final = base / name
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=base))
    try:
        result.report_path = str(final / "index.html")
        a = result.artifacts
        figures: list[tuple[str, str]] = []
        metrology = a.get("metrology") or {}
        for kind in ("sphere", "ball_bar", "plane"):
            if metrology.get(kind):
                f = _fig_error_maps(kind, metrology[kind], tmp)
                if f:
                    figures.append((f"Error map: {kind.replace('_', ' ')}", f))
        for title, f in (("Residual histograms", _fig_histograms(metrology, tmp)),
                         ("Fringe modulation map", _fig_modulation(a.get("modulation") or {},
                                                                   a.get("dead_zones"), tmp)),
                         ("Pattern/trigger sync", _fig_sync(a.get("sync") or {}, tmp)),
                         ("Decode coverage", _fig_missing(a.get("coverage_missing"), tmp))):
            if f:
                figures.append((title, f))
        d = result.to_dict()
        text = json.dumps(d, indent=2, sort_keys=True)
        (tmp / "result.json").write_text(text + "\n")
        (tmp / "index.html").write_text(_page(d, figures, text))
        if final.exists():
            import shutil

            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("self-test report written to %s", final / "index.html")
    return final / "index.html"


def _page(d: dict[str, Any], figures: list[tuple[str, str]], json_text: str) -> str:
    verdict = "PASS" if d["passed"] else "FAIL"
    colour = _STATUS_COLOUR["pass" if d["passed"] else "fail"]
    u = d["unit"]
    rows = []
    for c in d["checks"]:
        lim = (c.get("limit") or {}).get("text", "")
        rows.append(
            f'<tr id="check-{html.escape(c["id"])}" data-status="{c["status"]}">'
            f'<td>{html.escape(c["name"])}<br><code>{html.escape(c["id"])}</code></td>'
            f'<td class="num">{_fmt_value(c["value"])} {html.escape(c.get("unit") or "")}</td>'
            f'<td>{html.escape(lim)}</td>'
            f'<td style="color:{_STATUS_COLOUR[c["status"]]};font-weight:bold">{c["status"].upper()}</td>'
            f'<td>{html.escape(c["reason"])}'
            f'<details><summary>details</summary><pre>{html.escape(json.dumps(c["details"], indent=1))}'
            f'</pre></details></td></tr>')
    figs = "\n".join(f'<figure><img src="{html.escape(f)}" alt="{html.escape(t)}">'
                     f"<figcaption>{html.escape(t)}</figcaption></figure>" for t, f in figures)
    safe_json = json_text.replace("</", "<\\/")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>Self-test {html.escape(str(u.get('serial', '')))} {verdict}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #1f2328; }}
.verdict {{ font-size: 2em; font-weight: bold; color: {colour}; }}
table {{ border-collapse: collapse; width: 100%; }}
td, th {{ border: 1px solid #d0d7de; padding: 4px 8px; vertical-align: top; font-size: 0.9em; }}
th {{ background: #f6f8fa; text-align: left; }}
td.num {{ text-align: right; white-space: nowrap; }}
figure {{ display: inline-block; margin: 0.5em; }}
img {{ max-width: 100%; border: 1px solid #d0d7de; }}
pre {{ font-size: 0.8em; max-height: 20em; overflow: auto; }}
</style></head><body>
<h1>Factory self-test report</h1>
<p class="verdict" id="verdict">{verdict}</p>
<p id="summary">{html.escape(d['summary'])}</p>
<table>
<tr><th>Unit serial</th><td id="serial">{html.escape(str(u.get('serial', '')))}</td>
<th>Model</th><td>{html.escape(str(u.get('model', '')))}</td></tr>
<tr><th>Firmware</th><td>{html.escape(str(u.get('firmware', '')))}</td>
<th>Hardware revision</th><td>{html.escape(str(u.get('hardware_revision', '')))}</td></tr>
<tr><th>Run</th><td id="run-id">{html.escape(d['run_id'])}</td>
<th>Started / finished (UTC)</th>
<td>{html.escape(d['started_at'])} / {html.escape(d['finished_at'])}</td></tr>
<tr><th>Station / operator</th><td>{html.escape(d['station'])} / {html.escape(d['operator'])}</td>
<th>Limits</th><td>revision {html.escape(str(d['limits'].get('revision', '')))}
(sha256 {html.escape(str(d['limits'].get('sha256', ''))[:12])}...)</td></tr>
<tr><th>Device URL</th><td colspan="3"><code>{html.escape(d['device_url'])}</code></td></tr>
</table>
<h2>Checks</h2>
<table id="checks">
<tr><th>Check</th><th>Value</th><th>Limit</th><th>Result</th><th>Reason</th></tr>
{''.join(rows)}
</table>
<h2>Figures</h2>
{figs or '<p>No figures (the run did not get far enough to scan).</p>'}
<p>How each figure is computed: docs/selftest.md of the scanner software
(VDI/VDE 2634 Part 2 probing error form PF and size PS, sphere-spacing error SD, flatness F).</p>
<script type="application/json" id="selftest-result">
{safe_json}
</script>
</body></html>
"""


def read_report(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The run JSON embedded in a report page (``index.html``) or its folder."""
    p = Path(path)
    if p.is_dir():
        p = p / "index.html"
    text = p.read_text(encoding="utf-8")
    m = re.search(r'<script type="application/json" id="selftest-result">\s*(.*?)\s*</script>', text, re.S)
    if m is None:
        raise ValueError(f"{p}: no embedded self-test result")
    return json.loads(m.group(1).replace("<\\/", "</"))


def self_contained_html(index: str | os.PathLike[str]) -> str:
    """The report page at ``index`` (``write_report``'s ``index.html``) as one HTML text, its
    figures inlined as ``data:image/png;base64`` URIs, so it can travel over the daemon's
    control API and be shown without access to the report folder."""
    import base64

    path = Path(index)
    text = path.read_text()

    def inline(m: re.Match[str]) -> str:
        name = html.unescape(m.group(1))
        f = path.parent / name
        if "/" in name or "\\" in name or not f.is_file():
            return m.group(0)
        return f'src="data:image/png;base64,{base64.b64encode(f.read_bytes()).decode("ascii")}"'

    return re.sub(r'src="([^":]+\.png)"', inline, text)
