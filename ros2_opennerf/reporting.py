"""Tables printed at the end of long commands."""

from __future__ import annotations

import math


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{100 * value:.1f}"
    return "-" if value is None else str(value)


MEAN_ROWS = (("mean", "mean: object paraphrases"), ("mean_labels", "mean: object labels"),
             ("mean_parts", "mean: parts"), ("mean_custom", "mean: --query-gt queries"))
"""metrics.json's means, as the tables name them (``mean`` is the headline: paraphrases, or labels when the scene
has none, see ``mean_of``)."""


def mean_rows(metrics: dict) -> list[tuple[str, dict]]:
    """(row name, means) of a metrics.json dict (or :meth:`Evaluation.to_json`), those that were measured."""
    rows = []
    for key, name in MEAN_ROWS:
        m = metrics.get(key) or {}
        if key == "mean" and metrics.get("mean_of", "label") == "label":
            if metrics.get("mean_labels"):
                continue  # the headline is the labels' mean: one row
            name = "mean: object labels"
        if any(isinstance(v, float) and not math.isnan(v) for v in m.values()):
            rows.append((name, m))
    return rows


def print_metrics_table(per_query: dict[str, dict], metrics: dict, title: str = "metrics") -> None:
    """Per-query AUPRC / FPR95 / AUROC (percent), the kind of query, the level used and the object ranked first,
    then the means of ``metrics`` (:meth:`Evaluation.to_json`)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for col in ("query", "kind", "AUPRC %", "FPR95 %", "AUROC %", "level", "ranked first"):
        table.add_column(col, justify="right" if col.endswith("%") else "left")
    for text, m in per_query.items():
        table.add_row(text, m.get("kind", ""), _fmt(m.get("auprc")), _fmt(m.get("fpr95")), _fmt(m.get("auroc")),
                      m.get("level", ""), str(m.get("top_object", "-")))
    for name, mean in mean_rows(metrics):
        table.add_row(name, "", _fmt(mean.get("auprc")), _fmt(mean.get("fpr95")), _fmt(mean.get("auroc")), "", "",
                      style="bold")
    Console(width=120).print(table)


def print_comparison(with_path: str, without_path: str) -> None:
    """Side-by-side table of two metrics.json files (with / without integration) and the difference of the means."""
    import json

    from rich.console import Console
    from rich.table import Table

    a = json.loads(open(with_path).read())
    b = json.loads(open(without_path).read())
    table = Table(title="held-out views: with vs without integration (percent)")
    for col in ("query", "AUPRC with", "AUPRC w/o", "FPR95 with", "FPR95 w/o", "AUROC with", "AUROC w/o",
                "first with", "first w/o"):
        table.add_column(col, justify="left" if col in ("query", "first with", "first w/o") else "right")
    for text, m in a["queries"].items():
        n = b["queries"].get(text, {})
        table.add_row(text, _fmt(m.get("auprc")), _fmt(n.get("auprc")), _fmt(m.get("fpr95")), _fmt(n.get("fpr95")),
                      _fmt(m.get("auroc")), _fmt(n.get("auroc")), str(m.get("top_object", "-")),
                      str(n.get("top_object", "-")))
    rows_b = dict(mean_rows(b))
    for name, ma in mean_rows(a):
        mb = rows_b.get(name, {})
        table.add_row(name, _fmt(ma.get("auprc")), _fmt(mb.get("auprc")), _fmt(ma.get("fpr95")),
                      _fmt(mb.get("fpr95")), _fmt(ma.get("auroc")), _fmt(mb.get("auroc")), "", "", style="bold")
    console = Console(width=140)
    console.print(table)
    for name, ma in mean_rows(a):
        mb = rows_b.get(name)
        if mb:
            console.print(f"integration - no integration ({name[6:]}): {100 * (ma['auprc'] - mb['auprc']):+.1f} "
                          f"AUPRC points, {100 * (ma['fpr95'] - mb['fpr95']):+.1f} FPR95 points")
    firsts = [(t, m.get("ranked_first")) for t, m in a["queries"].items() if m.get("kind") not in ("label", "part")]
    if firsts:
        console.print("queries other than the labels ranking the right object first (with integration): "
                      + ", ".join(f"{t}: {'yes' if ok else 'no'}" for t, ok in firsts))


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 3:
        print("usage: python -m ros2_opennerf.reporting WITH/metrics.json WITHOUT/metrics.json", file=sys.stderr)
        sys.exit(2)
    print_comparison(sys.argv[1], sys.argv[2])
