"""The eval report: one self-contained HTML page (plots and frames embedded as base64 images).

Opens from disk with no server and no network. A script in the page sets ``data-images-loaded`` on
<body> to "loaded/total" once the page has loaded, so a headless browser can check every image shows.
"""
from __future__ import annotations

import base64
import html
import io

import numpy as np

from core.pose_errors import THRESHOLD_KEYS, THRESHOLDS

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0;background:#f4f5f7;color:#1d2330}
header{background:#1d2330;color:#fff;padding:18px 32px}header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;color:#b8c0d0;font-size:14px}main{padding:16px 32px;max-width:1400px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px #0002;padding:14px 20px;margin:16px 0}
h2{font-size:17px;margin:4px 0 12px}table{border-collapse:collapse;font-size:14px}
th,td{padding:5px 12px;text-align:right;border-bottom:1px solid #e4e7ec}th{background:#f0f2f5}
td:first-child,th:first-child{text-align:left}tr.mean td{font-weight:600;border-top:2px solid #1d2330}
.good{color:#137333}.bad{color:#b3261e}.note{color:#5f6b7a;font-size:13px}
.plots img{max-width:100%;height:auto}.gallery{display:grid;grid-template-columns:repeat(auto-fill,minmax(420px,1fr));gap:14px}
figure{margin:0;background:#fafbfc;border:1px solid #e4e7ec;border-radius:6px;overflow:hidden}
figure img{width:100%;display:block}figcaption{padding:6px 10px;font-size:13px}
figure.flagged{border:2px solid #d93025}.badge{background:#d93025;color:#fff;border-radius:4px;padding:1px 6px;
font-size:12px;margin-left:6px}.key span{display:inline-block;width:14px;height:4px;margin:0 4px 3px 12px}
"""

_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute('data-images-loaded', ok + '/' + imgs.length);
});
"""


def png_data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


def jpeg_data_uri(jpg: bytes) -> str:
    return "data:image/jpeg;base64," + base64.b64encode(jpg).decode()


def _fig_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def plot_errors_vs_frame(rows: list[dict]) -> bytes:
    """Rotation and translation error against frame index, one series per part; flagged frames ringed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(11, 5.6), sharex=True)
    for part in sorted({r["part"] for r in rows}):
        rs = sorted((r for r in rows if r["part"] == part), key=lambda r: r["index"])
        x = np.array([r["index"] for r in rs], float)
        gap = np.flatnonzero(np.diff(x) > 1) + 1  # frames where the part is not scored: break the line
        for ax, key, scale in ((axes[0], "rot_err_deg", 1.0), (axes[1], "trans_err_m", 100.0)):
            y = np.array([r[key] * scale for r in rs])
            ax.plot(np.insert(x, gap, np.nan), np.insert(y, gap, np.nan), ".-", ms=4, lw=1, label=part)
            fx = [r["index"] for r in rs if r["flagged"]]
            fy = [r[key] * scale for r in rs if r["flagged"]]
            if fx:
                ax.plot(fx, fy, "o", mfc="none", mec="#d93025", ms=9, mew=1.5)
    handles, names = axes[0].get_legend_handles_labels()
    if any(r["flagged"] for r in rows):
        handles.append(matplotlib.lines.Line2D([], [], ls="", marker="o", mfc="none", mec="#d93025", ms=9, mew=1.5))
        names.append("label flagged")
    for ax, ylabel, lines in ((axes[0], "rotation error (deg)", (5, 10)), (axes[1], "translation error (cm)", (2, 5, 10))):
        for v in lines:
            ax.axhline(v, color="#999", lw=0.8, ls="--")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("frame index (red rings: label flagged by the quality check)")
    fig.tight_layout()
    # right of the axes, never over the data (savefig's tight box takes it in)
    fig.legend(handles, names, fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 0.97), frameon=False)
    return _fig_png(fig)


def plot_error_distributions(rows: list[dict]) -> bytes:
    """Cumulative distributions of rotation and translation error per class, thresholds dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    classes = sorted({r["class"] for r in rows})
    for cls in classes:
        rot = np.sort([r["rot_err_deg"] for r in rows if r["class"] == cls])
        tr = np.sort([r["trans_err_m"] * 100 for r in rows if r["class"] == cls])
        q = np.arange(1, len(rot) + 1) / len(rot)
        axes[0].step(rot, q, where="post", label=cls)
        axes[1].step(tr, q, where="post", label=cls)
    allrot = [r["rot_err_deg"] for r in rows]
    alltr = [r["trans_err_m"] * 100 for r in rows]
    axes[2].scatter(alltr, allrot, s=8, alpha=0.6, c="#3367d6")
    for (d, m) in THRESHOLDS:
        axes[2].add_patch(matplotlib.patches.Rectangle((0, 0), m * 100, d, fill=False, ec="#999", ls="--", lw=0.8))
    for v in (5, 10):
        axes[0].axvline(v, color="#999", lw=0.8, ls="--")
    for v in (2, 5, 10):
        axes[1].axvline(v, color="#999", lw=0.8, ls="--")
    axes[0].set(xlabel="rotation error (deg)", ylabel="fraction of frames", xlim=(0, None), ylim=(0, 1.02))
    axes[1].set(xlabel="translation error (cm)", xlim=(0, None), ylim=(0, 1.02))
    axes[2].set(xlabel="translation error (cm)", ylabel="rotation error (deg)", xlim=(0, None), ylim=(0, None),
                title="every frame; boxes: the four thresholds")
    axes[2].title.set_fontsize(9)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    # one legend for both distribution panels, right of the figure: a corner of a CDF is not free
    # (a class with large errors crosses the lower right)
    fig.legend(*axes[0].get_legend_handles_labels(), fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 0.95),
               frameon=False, title="class", title_fontsize=8)
    return _fig_png(fig)


def _fmt(v, digits=2) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "&ndash;"
    return f"{v:.{digits}f}"


def _acc(v, unresolved: bool = False) -> str:
    if v is None or not np.isfinite(v):
        return "<td>&ndash;</td>"
    cls = "good" if v >= 0.8 else "bad" if v < 0.3 else ""
    if unresolved:  # the labels' own uncertainty is too large for this threshold (docs/uncertainty.md)
        return f'<td class="{cls} unresolved" title="the labels cannot resolve this accuracy">{100 * v:.1f}&dagger;</td>'
    return f'<td class="{cls}">{100 * v:.1f}</td>'


def _table(rows: list[tuple[str, dict]], mean: dict | None, first_col: str, pooled: dict | None = None,
           unresolved: dict | None = None) -> str:
    """``unresolved``: {row name: accuracy keys the labels cannot resolve}, marked with a dagger."""
    unresolved = unresolved or {}
    head = (f"<tr><th>{first_col}</th><th>frames</th><th>R<sub>e</sub> (&deg;)</th><th>R<sub>e</sub> SAFAG (&deg;)</th>"
            "<th>T<sub>e</sub> (cm)</th>" + "".join(f"<th>{int(d)}&deg;{int(m * 100)}cm (%)</th>" for d, m in THRESHOLDS)
            + "<th>flagged</th><th>missing</th></tr>")
    body = []
    for name, s in rows:
        body.append(f"<tr><td>{html.escape(name)}</td><td>{s.get('n', 0)}</td><td>{_fmt(s.get('rot_err_deg'))}</td>"
                    f"<td>{_fmt(s.get('rot_err_safag_deg'))}</td><td>{_fmt(s.get('trans_err_cm'))}</td>"
                    + "".join(_acc(s.get(k), k in unresolved.get(name, ())) for k in THRESHOLD_KEYS)
                    + f"<td>{s.get('n_flagged', 0)}</td><td>{s.get('n_missing', 0)}</td></tr>")
    if mean and mean.get("n_classes"):
        body.append(f'<tr class="mean"><td>mean over {mean["n_classes"]} classes</td><td></td>'
                    f"<td>{_fmt(mean['rot_err_deg'])}</td><td>{_fmt(mean['rot_err_safag_deg'])}</td>"
                    f"<td>{_fmt(mean['trans_err_cm'])}</td>" + "".join(_acc(mean[k]) for k in THRESHOLD_KEYS)
                    + "<td></td><td></td></tr>")
    if pooled and pooled.get("n"):
        body.append(f'<tr class="mean"><td>all part-frames, pooled</td><td>{pooled["n"]}</td>'
                    f"<td>{_fmt(pooled['rot_err_deg'])}</td><td>{_fmt(pooled['rot_err_safag_deg'])}</td>"
                    f"<td>{_fmt(pooled['trans_err_cm'])}</td>" + "".join(_acc(pooled[k]) for k in THRESHOLD_KEYS)
                    + f"<td>{pooled.get('n_flagged', 0)}</td><td>{pooled.get('n_missing', 0)}</td></tr>")
    return f"<table>{head}{''.join(body)}</table>"


# what the colours of the accuracy cells mean (set by _acc); said once under every table that has them
_ACC_KEY = ('<p class="note">Accuracy cells: <span class="good">green</span> at least 80 %, '
            '<span class="bad">red</span> under 30 % of frames within both limits.</p>')


def _methods_section(methods: list[dict]) -> str:
    """Every method side by side: the mean over classes, then each class's rotation error."""
    if len(methods) < 2:
        return ""
    means = _table([(m["name"], {**m["summary"]["mean_over_classes"], "n": m["summary"]["overall"].get("n", 0),
                                 "n_missing": m["summary"]["overall"].get("n_missing", 0),
                                 "n_flagged": m["summary"]["overall"].get("n_flagged", 0)}) for m in methods],
                   None, "method: mean over classes")
    classes = [c for c in methods[0]["summary"]["per_class"]]
    rules = "".join(f" {html.escape(m['name'])}: an oriented box fitted to the segmented points, its axes set by "
                    f"the class rules ({html.escape(m['rules'])}); no network, the floor a learned method should clear."
                    for m in methods if m.get("rules"))
    head = "<tr><th>class</th>" + "".join(f"<th>{html.escape(m['name'])}</th>" for m in methods) + "</tr>"
    body = "".join(f"<tr><td>{html.escape(c)}</td>" + "".join(
        f"<td>{_fmt(m['summary']['per_class'].get(c, {}).get('rot_err_deg'))}</td>" for m in methods) + "</tr>" for c in classes)
    return (f"<section><h2>Methods side by side</h2>{means}<p class=\"note\">The same labels, frames and segmentation "
            f"for every method; the last is the headline below. Errors and accuracies: the mean over classes (each "
            f"class's part-frames pooled, then every class weighed alike); frames, flagged, missing: counts over all "
            f"part-frames.{rules}</p>{_ACC_KEY}"
            f"<h3>R<sub>e</sub> (&deg;) per class (each class's part-frames pooled)</h3>"
            f"<table>{head}{body}</table></section>")


def _unresolved(scores: dict) -> dict:
    per = (scores.get("label_uncertainty") or {}).get("per_class", {})
    return {c: {k for k, ok in (e.get("resolves") or {}).items() if not ok} for c, e in per.items()}


def _label_uncertainty_section(scores: dict) -> str:
    """Per class the method's median errors beside the labels' own 95 % bounds, and the accuracies
    the labels cannot resolve."""
    lu = scores.get("label_uncertainty") or {}
    per = lu.get("per_class") or {}
    if not per:
        return ""
    head = ("<tr><th>class</th><th>frames</th><th>method R<sub>e</sub> median (&deg;)</th>"
            "<th>labels' rotation 95 % bound: median / p95 (&deg;)</th><th>method T<sub>e</sub> median (mm)</th>"
            "<th>labels' translation 95 % bound: median / p95 (mm)</th><th>accuracies the labels cannot resolve</th></tr>")
    body = []
    names = dict(zip(THRESHOLD_KEYS, (f"{int(d)}&deg;{int(m * 100)}cm" for d, m in THRESHOLDS)))
    for c, e in per.items():
        if not e.get("n_with_uncertainty"):
            body.append(f"<tr><td>{html.escape(c)}</td><td>{e['n']}</td><td>{_fmt(e['model_rot_err_median_deg'])}</td>"
                        f"<td>unknown</td><td>{_fmt(e['model_trans_err_median_mm'], 1)}</td><td>unknown</td>"
                        "<td>(labels without uncertainty: re-run gt labels)</td></tr>")
            continue
        bad = [names[k] for k, ok in e["resolves"].items() if not ok]
        body.append(f"<tr><td>{html.escape(c)}</td><td>{e['n']}</td><td>{_fmt(e['model_rot_err_median_deg'])}</td>"
                    f"<td>{_fmt(e['label_rot_bound95_median_deg'])} / {_fmt(e['label_rot_bound95_p95_deg'])}</td>"
                    f"<td>{_fmt(e['model_trans_err_median_mm'], 1)}</td>"
                    f"<td>{_fmt(e['label_trans_bound95_median_mm'], 1)} / {_fmt(e['label_trans_bound95_p95_mm'], 1)}</td>"
                    f"<td class=\"{'bad' if bad else 'good'}\">{', '.join(bad) or 'none'}</td></tr>")
    frac = lu.get("resolve_fraction", 0.5)
    return (f"<section><h2>Label uncertainty</h2><table>{head}{''.join(body)}</table><p class=\"note\">Each label carries "
            f"a 95 % bound on its own rotation and translation error (docs/uncertainty.md). An accuracy counts as resolved "
            f"for a class when the 95th percentile of its labels' bounds is at most {frac:g} of the accuracy's limits; "
            f"unresolved accuracies are marked &dagger; in the tables: there the labels, not the method, may decide "
            f"whether a frame counts.</p></section>")


def build_report_html(scores: dict, gallery: list[dict], title: str) -> str:
    """The report page. ``scores`` as eval writes to scores.json; ``gallery`` a list of {"jpeg": bytes,
    "caption": str, "flagged": bool} (colour frames with the boxes drawn on)."""
    rows = scores["frames"]
    summ = scores["summary"]
    parts = [(f"{p} ({s['class']})", s) for p, s in summ["per_part"].items()]
    plots = ""
    if rows:
        plots = (f'<img alt="error against frame index" src="{png_data_uri(plot_errors_vs_frame(rows))}">'
                 f'<img alt="error distributions" src="{png_data_uri(plot_error_distributions(rows))}">')
    else:
        plots = '<p class="note">No frame was scored, so there is nothing to plot.</p>'
    figs = []
    for g in gallery:
        badge = '<span class="badge">label flagged</span>' if g["flagged"] else ""
        figs.append(f'<figure class="{"flagged" if g["flagged"] else ""}"><img alt="frame" src="{jpeg_data_uri(g["jpeg"])}">'
                    f"<figcaption>{g['caption']}{badge}</figcaption></figure>")
    skipped = scores.get("skipped", [])
    o = summ["overall"]
    notes = [f"{o.get('n', 0)} part-frames scored", f"{o.get('n_missing', 0)} without a prediction",
             f"{o.get('n_flagged', 0)} with a flagged label", f"{len(skipped)} skipped (too few segmented points)"]
    records = (scores.get("refiner") or {}).get("records", [])
    if records:
        mounted = sum(r["front_axis"] == "mount" for r in records)
        by_handle = [r for r in records if r["side"] == "handle"]
        notes.append(f"refiner: {mounted} part-frames set from the front a handle stands on; door hinge side "
                     f"set by a handle in {len(by_handle)} ({sum(r['turned'] for r in by_handle)} turned)")
    seg = scores.get("segmentation")
    seg_line = "" if not seg else (f"<p>segmentation: {html.escape(seg)}"
                                   + ("; the scores measure pose estimation alone, not detection" if seg.startswith("oracle")
                                      else "") + "</p>")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{_CSS}</style>
<script>{_SCRIPT}</script></head>
<body data-images-loaded="pending">
<header><h1>{html.escape(title)}</h1><p>method: {html.escape(str(scores.get('method')))} &middot; {' &middot; '.join(notes)}</p>{seg_line}</header>
<main>
{_methods_section(scores.get("methods", []))}
<section><h2>Per class: {html.escape(str(scores.get('method')))}</h2>{_table(list(summ['per_class'].items()), summ['mean_over_classes'], 'class', summ['overall'], _unresolved(scores))}
<p class="note">R<sub>e</sub>: symmetry-aware rotation error (CONVENTIONS.md); R<sub>e</sub> SAFAG: the SAFAG code's protocol;
T<sub>e</sub>: distance between box centres. Accuracy: fraction of frames within both limits (the paper's AP);
a frame without a prediction counts as outside every limit. Class rows: that class's part-frames pooled. Mean row: the
mean over classes, every class weighed alike, as the paper reports it. Last row: every part-frame pooled (the class
with the most frames weighs most).</p>{_ACC_KEY}</section>
{_label_uncertainty_section(scores)}
<section><h2>Per part</h2>{_table(parts, None, 'part')}<p class="note">Each row: that part's frames pooled.</p></section>
<section class="plots"><h2>Errors</h2>{plots}</section>
<section><h2>Sample frames</h2><p class="note key">colour image through T<sub>kc</sub>:
<span style="background:#ffe100"></span>label box <span style="background:#ff3cff"></span>prediction box;
part axes <span style="background:#ff0000"></span>x <span style="background:#00c800"></span>y
<span style="background:#0000ff"></span>z (thick: label, thin: prediction);
a red border: a frame whose label the quality check flagged</p>
<div class="gallery">{''.join(figs) or '<p class="note">No frames to show.</p>'}</div></section>
</main></body></html>
"""
