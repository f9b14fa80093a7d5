"""``report.html``: the page a person opens. Self-contained apart from its images, which it loads by ``<img>``
with relative paths (tiles, crops, maps), so it works from ``file://`` and offline: no fetch, no XHR, no
external script or style. The mosaic viewer is a few lines of plain JavaScript over the tile pyramid."""

from __future__ import annotations

import html
import json
import math

_CSS = """
body{font-family:system-ui,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#263238;color:#fff;padding:10px 18px}
header h1{font-size:19px;margin:0}
.warn{color:#8a4b00;background:#fff4e0;border-left:4px solid #e6aa1e;padding:4px 8px}
header p{margin:4px 0 0;font-size:13px;opacity:.85}
section{padding:8px 18px}
h2{font-size:16px;border-bottom:1px solid #ccc;padding-bottom:3px}
table{border-collapse:collapse;font-size:12px}
td,th{border:1px solid #ddd;padding:3px 6px;text-align:left;vertical-align:middle}
th{background:#eceff1}
#viewer{position:relative;width:100%;height:72vh;overflow:hidden;background:#262626;cursor:grab;
 border:1px solid #444;touch-action:none}
#plane{position:absolute;left:0;top:0;transform-origin:0 0}
#plane img{position:absolute;image-rendering:auto;user-select:none;-webkit-user-drag:none}
#marks{position:absolute;left:0;top:0;width:100%;height:100%;pointer-events:none}
.mark{position:absolute;border:2px solid #ff3b3b;border-radius:50%;pointer-events:auto;cursor:pointer;
 box-shadow:0 0 0 1px #000}
.mark span{position:absolute;left:100%;top:-4px;color:#fff;font-size:11px;background:rgba(0,0,0,.6);
 padding:0 3px;white-space:nowrap}
#tools{margin:6px 0;font-size:13px}
#tools button{margin-right:4px}
.kv td:first-child{font-weight:600}
.crop{max-width:160px;max-height:120px;image-rendering:pixelated}
.legend span{display:inline-block;width:12px;height:12px;margin:0 3px 0 10px;vertical-align:middle}
tr.hl{background:#fff3c4}
.figs img{max-width:48%;margin-right:1%;vertical-align:top;border:1px solid #ccc}
"""

_JS = r"""
(function(){
  var D = JSON.parse(document.getElementById('report-data').textContent);
  var errs = [];
  window.addEventListener('error', function(e){ errs.push(String(e.message)); flag(); });
  var viewer = document.getElementById('viewer'), plane = document.getElementById('plane'),
      marks = document.getElementById('marks');
  var P = D.pyramid, T = P.tile, L = P.levels.length;
  var z = 1, ox = 0, oy = 0, level = -1, made = {}, requested = 0, loaded = 0, failed = 0;
  function flag(){
    var b = document.body;
    b.setAttribute('data-tiles-requested', requested);
    b.setAttribute('data-tiles-loaded', loaded);
    b.setAttribute('data-tiles-failed', failed);
    b.setAttribute('data-js-errors', errs.length);
    var s = document.getElementById('status');
    if (s) s.textContent = 'level ' + level + ', tiles ' + loaded + '/' + requested +
        (failed ? ', ' + failed + ' failed' : '') + ', zoom ' + z.toFixed(3);
  }
  function fit(){
    var w = viewer.clientWidth, h = viewer.clientHeight;
    if (!(D.mosaic.width > 0 && D.mosaic.height > 0)){ flag(); return; }
    z = Math.min(w / D.mosaic.width, h / D.mosaic.height) * 0.95;
    ox = (w - D.mosaic.width * z) / 2; oy = (h - D.mosaic.height * z) / 2; draw();
  }
  function draw(){
    var k = Math.max(0, Math.min(L - 1, Math.floor(Math.log2(1 / z) + 0.25)));
    if (k !== level){
      level = k;
      var all = plane.querySelectorAll('img');
      for (var i = 0; i < all.length; i++) all[i].style.display = (all[i].dataset.level == k) ? '' : 'none';
    }
    var lv = P.levels[k], f = Math.pow(2, k), span = T * f;
    var w = viewer.clientWidth, h = viewer.clientHeight;
    var x0 = -ox / z, y0 = -oy / z, x1 = (w - ox) / z, y1 = (h - oy) / z;
    for (var n = 0; n < lv.tiles.length; n++){
      var c = lv.tiles[n][0], r = lv.tiles[n][1];
      if ((c + 1) * span < x0 || c * span > x1 || (r + 1) * span < y0 || r * span > y1) continue;
      var key = k + '/' + c + '_' + r;
      if (made[key]) continue;
      var im = document.createElement('img');
      im.dataset.level = k;
      im.style.left = (c * span) + 'px'; im.style.top = (r * span) + 'px';
      im.style.width = span + 'px'; im.style.height = span + 'px';
      im.alt = '';
      im.onload = function(){ loaded++; flag(); };
      im.onerror = function(){ failed++; errs.push('tile failed: ' + this.src); flag(); };
      im.src = D.tiles_dir + '/' + key + '.' + P.ext;
      plane.appendChild(im); made[key] = true; requested++;
    }
    plane.style.transform = 'translate(' + ox + 'px,' + oy + 'px) scale(' + z + ')';
    var ms = marks.children;
    for (var m = 0; m < ms.length; m++){
      var F = D.findings[m], rad = Math.max(7, F.radius_px * z);
      ms[m].style.left = (ox + F.mosaic_xy[0] * z - rad) + 'px';
      ms[m].style.top = (oy + F.mosaic_xy[1] * z - rad) + 'px';
      ms[m].style.width = ms[m].style.height = (2 * rad) + 'px';
    }
    flag();
  }
  function zoomAt(px, py, factor){
    var nz = Math.max(1 / Math.pow(2, L + 1), Math.min(8, z * factor));
    ox = px - (px - ox) * nz / z; oy = py - (py - oy) * nz / z; z = nz; draw();
  }
  function show(F){
    var w = viewer.clientWidth, h = viewer.clientHeight;
    z = 1; ox = w / 2 - F.mosaic_xy[0]; oy = h / 2 - F.mosaic_xy[1]; draw();
    viewer.scrollIntoView({block: 'nearest'});
  }
  D.findings.forEach(function(F, i){
    var d = document.createElement('div'); d.className = 'mark'; d.title = F.id + ' ' + F.label;
    var s = document.createElement('span'); s.textContent = F.id; d.appendChild(s);
    d.onclick = function(){
      var rows = document.querySelectorAll('tr.hl');
      for (var q = 0; q < rows.length; q++) rows[q].className = '';
      var row = document.getElementById('row-' + F.id);
      if (row){ row.className = 'hl'; row.scrollIntoView({block: 'center'}); }
    };
    marks.appendChild(d);
    var row = document.getElementById('row-' + F.id);
    if (row) row.onclick = function(){ show(F); };
  });
  viewer.addEventListener('wheel', function(e){
    e.preventDefault(); var r = viewer.getBoundingClientRect();
    zoomAt(e.clientX - r.left, e.clientY - r.top, e.deltaY < 0 ? 1.25 : 0.8);
  }, {passive: false});
  var drag = null;
  viewer.addEventListener('pointerdown', function(e){ drag = [e.clientX, e.clientY, ox, oy]; });
  window.addEventListener('pointerup', function(){ drag = null; });
  window.addEventListener('pointermove', function(e){
    if (!drag) return; ox = drag[2] + e.clientX - drag[0]; oy = drag[3] + e.clientY - drag[1]; draw();
  });
  document.getElementById('zin').onclick = function(){ zoomAt(viewer.clientWidth / 2, viewer.clientHeight / 2, 2); };
  document.getElementById('zout').onclick = function(){ zoomAt(viewer.clientWidth / 2, viewer.clientHeight / 2, 0.5); };
  document.getElementById('zfit').onclick = fit;
  document.getElementById('zfull').onclick = function(){ zoomAt(viewer.clientWidth / 2, viewer.clientHeight / 2, 1 / z); };
  window.addEventListener('resize', draw);
  fit();
  // report.html#F003 opens on that finding at inspection resolution.
  var want = decodeURIComponent(location.hash.slice(1));
  D.findings.forEach(function(F){ if (F.id === want) show(F); });
})();
"""


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v, nd=3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return f"{v:.{nd}f}"
    return _esc(v)


def render_html(doc: dict) -> str:
    """The page from the report's document (what ``report/report.json`` holds, plus paths)."""
    s = doc["summary"]
    m = doc["mosaic"]
    r = doc["resolution"]
    data = {"pyramid": doc["pyramid"], "tiles_dir": doc["tiles_dir"], "mosaic": {"width": m["width"],
            "height": m["height"]},
            "findings": [{"id": f["id"], "label": f["label"], "mosaic_xy": f["mosaic_xy"],
                          "radius_px": max(8.0, float(f.get("radius_px", 8.0)))}
                         for f in doc["findings"]]}
    blob = json.dumps(data).replace("</", "<\\/")
    head_kv = [("scene", s.get("scene", "-")), ("captures", s.get("captures", len(doc["captures"]))),
               ("captured coverage", s.get("captured_coverage")), ("footprint coverage", s.get("footprint_coverage")),
               ("true pointing error, mean (deg)", s.get("true_error_mean_deg")),
               ("measured pointing error, mean (deg)", s.get("measured_error_mean_deg")),
               ("micro-targets found / present", f"{s.get('micro_targets_found', '-')} / "
                                                 f"{s.get('micro_targets_present', '-')}"),
               ("sweep time (s)", s.get("sweep_time_s")), ("report built in (s)", doc["build_s"])]
    kv = "".join(f"<tr><td>{_esc(k)}</td><td>{_fmt(v)}</td></tr>" for k, v in head_kv)
    frows = []
    for f in doc["findings"]:
        crop = f'<img class="crop" src="{_esc(f["crop"])}" alt="{_esc(f["id"])}">' if f.get("crop") else "-"
        p = f["p_N_m"]
        frows.append(
            f'<tr id="row-{_esc(f["id"])}"><td>{_esc(f["id"])}</td><td>{_esc(f["label"])}</td>'
            f'<td>{f["score"]:.2f}</td><td>{f["size_mm"]:.1f}</td>'
            f'<td>{f["mosaic_xy"][0]:.0f}, {f["mosaic_xy"][1]:.0f}</td>'
            f'<td>{f["nav_uv"][0]:.2f}, {f["nav_uv"][1]:.2f}</td>'
            f'<td>{p[0]:+.3f}, {p[1]:+.3f}, {p[2]:.3f}</td><td>{f["views"]}</td><td>{crop}</td></tr>')
    head = ("<table><tr><th>id</th><th>class</th><th>score</th><th>size (mm)</th><th>mosaic px</th>"
            "<th>nav px</th><th>p_N (m)</th><th>views</th><th>crop</th></tr>")
    off = doc.get("off_surface") or []
    findings_table = ((head + "".join(frows) + "</table>") if frows
                      else "<p>No findings.</p>" if off else "<p>No detections.</p>")
    if off:  # what a detector said off the surface is said, not dropped unseen
        findings_table += (f'<p>{len(off)} detection{"s" if len(off) != 1 else ""} lay off the surface (outside the '
                           f'partition frame\'s surface mask: the background at its outline) and '
                           f'{"are" if len(off) != 1 else "is"} not counted as findings: capture '
                           + ", ".join(f'{o["capture"]} at navigation px {o["nav_uv"][0]:.0f}, {o["nav_uv"][1]:.0f}'
                                       for o in off[:20])
                           + (f", and {len(off) - 20} more" if len(off) > 20 else "")
                           + ' (<code>off_surface</code> in report/report.json).</p>')
    crows = "".join(
        f"<tr><td>{c['index']}</td><td>{c['task']}</td><td>{_fmt(c['gsd_mm'])}</td><td>{_fmt(c['incidence_deg'], 1)}</td>"
        f"<td>{_fmt(c['range_m'], 2)}</td><td>{_esc(c['registration'])}</td><td>{c['tied']}</td>"
        f"<td>{_fmt(c['shift_px'], 1)}</td></tr>" for c in doc["captures"])
    skipped = "".join(f"<li>capture {i}: {_esc(why)}</li>" for i, why in m["skipped"])
    figs = "".join(f'<img src="{_esc(p)}" alt="{_esc(p)}">' for p in doc["figures"])
    cov = r["coverage_at_resolution"]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>microinspect report: {_esc(doc['title'])}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>{_CSS}</style></head>
<body>
<header><h1>Inspection report: {_esc(doc['title'])}</h1>
<p>{len(doc['findings'])} findings; coverage at resolution {_fmt(cov, 3)} (GSD &le; {r['budget_mm']:.3f} mm/px:
{r['px_across']:g} px across {r['target_mm']:.2f} mm, {_esc(r['target_source'])}); microinspect {_esc(doc['version'])}</p></header>
<section><h2>Surface mosaic</h2>
<div id="tools"><button id="zin">+</button><button id="zout">&minus;</button><button id="zfit">fit</button>
<button id="zfull">1:1 (inspection resolution)</button> <span id="status"></span>
<span class="legend"><span style="background:#ff00ff"></span>registration refused (seam)
<span style="background:#ff8c00"></span>tied to no neighbour <span style="border:2px solid #ff3b3b;border-radius:50%"></span>finding</span></div>
<div id="viewer"><div id="plane"></div><div id="marks"></div></div>
<p>{m['width']} &times; {m['height']} px at {m['scale']:.2f} mosaic px per navigation px; {m['placed']} captures placed,
{m['refused']} with a refused registration, {m['pairs']} pairwise matches, {m['untied']} tied to no neighbour.
Wheel to zoom, drag to pan, click a finding.</p>
{f'<ul>{skipped}</ul>' if skipped else ''}
</section>
<section><h2>Findings</h2>{findings_table}</section>
<section><h2>Resolution</h2>
<p>Coverage at resolution: <b>{_fmt(cov, 3)}</b> of the surface captured sharp at &le; {r['budget_mm']:.3f} mm/px;
captured sharp at any GSD: {_fmt(r['coverage_sharp'], 3)}. GSD per capture: median {_fmt(r['gsd_median_mm'])} mm/px
(range {_fmt(r['gsd_min_mm'])} to {_fmt(r['gsd_max_mm'])}).</p>
{f'<p class="warn">{_esc(r["advice"])}.</p>' if r.get("advice") else ''}
<p class="legend"><span style="background:#28b446"></span>&le; budget <span style="background:#e6aa1e"></span>&le; 2&times; budget
<span style="background:#d23228"></span>&gt; 2&times; budget <span style="background:#787878"></span>not captured sharp</p>
{f'<img src="{_esc(doc["gsd_map"])}" alt="GSD map" style="max-width:100%;image-rendering:pixelated">' if doc.get("gsd_map") else '<p>No surface cells (no windows).</p>'}
<table><tr><th>capture</th><th>window</th><th>GSD (mm/px)</th><th>incidence (deg)</th><th>range (m)</th>
<th>registration</th><th>neighbours tied</th><th>refinement shift (px)</th></tr>{crows}</table></section>
<section><h2>Run</h2><table class="kv">{kv}</table><div class="figs">{figs}</div></section>
<script type="application/json" id="report-data">{blob}</script>
<script>{_JS}</script>
</body></html>
"""
