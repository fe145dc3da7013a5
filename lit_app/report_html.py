"""The report as one self-contained HTML page (pictures inlined), filled into templates/report.html."""
from __future__ import annotations

import base64
import html
from pathlib import Path
from string import Template

from lit import units
from lit.cost.inspection import LayerReport
from lit.formats.provenance import produced_by
from lit_app.data import PrunePreview

TEMPLATE = Template((Path(__file__).parent / "templates" / "report.html").read_text())


def report_html(label: str, reports: list[LayerReport], rows: list[dict], threshold: float,
                pictures: dict[str, bytes], preview: PrunePreview | None) -> str:
    """Totals (from ``reports``), the per-layer table (``rows``, as the overview shows them), and, where the
    model can be pruned, the prune figures and the kept-because list."""
    made = produced_by({"threshold": threshold})
    provenance = (f"LIT {made['lit']} (torch {made['torch']}, ONNX Runtime {made['onnxruntime']}, Python "
                  f"{made['python']}) on {made['machine']}, {made['date']}; threshold {threshold:.3g}"
                  + (f", round-to {preview.round_to}" if preview is not None else ""))
    return TEMPLATE.substitute(
        provenance=html.escape(provenance),
        label=html.escape(label), layers=len(reports), params=units.count(sum(r.layer.params for r in reports)),
        channels=sum(r.layer.channels for r in reports), unused_channels=sum(len(r.unused_channels) for r in reports),
        threshold=f"{threshold:.3g}", prune=_prune_section(preview, pictures) if preview is not None else "",
        unused_picture=_picture(pictures, "unused", "unused fraction per layer"), table=_table(rows))


def _picture(pictures: dict[str, bytes], key: str, caption: str) -> str:
    if key not in pictures:
        return ""
    data_uri = base64.b64encode(pictures[key]).decode()
    return f'<figure><img src="data:image/png;base64,{data_uri}" alt="{caption}"><figcaption>{caption}</figcaption></figure>'


def _prune_section(preview: PrunePreview, pictures: dict[str, bytes]) -> str:
    (p0, p1), (m0, m1) = preview.params, preview.macs
    parts = [f"<h2>Prune at threshold {preview.threshold:.3g}</h2><p>parameters {units.change(p0, p1)}, "
             f"MACs {units.change(m0, m1)}; output change {preview.output_change:.1e}; self-check "
             f"{preview.self_check_error:.0e} (the pruned model computes the masked original)</p>",
             _picture(pictures, "curve", "pruning curve"), _picture(pictures, "profile", "width profile")]
    kept = [g for g in preview.groups if g["kept because"]]
    if kept:
        parts.append("<h3>Kept because</h3><ul>" + "".join(
            f"<li><b>{html.escape(g['members'])}</b> ({g['before']} channels): {html.escape(g['kept because'])}</li>"
            for g in kept) + "</ul>")
    return "".join(parts)


def _table(rows: list[dict]) -> str:
    keys = list(rows[0]) if rows else []
    head = "<tr>" + "".join(f"<th>{html.escape(k)}</th>" for k in keys) + "</tr>"
    return head + "".join("<tr>" + "".join(f"<td>{html.escape(str(r[k]))}</td>" for k in keys) + "</tr>" for r in rows)
