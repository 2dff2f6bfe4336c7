"""Tables printed at the end of long commands."""

from __future__ import annotations

import math


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{100 * value:.1f}"
    return "-" if value is None else str(value)


def print_metrics_table(per_query: dict[str, dict], mean: dict[str, float], title: str = "metrics") -> None:
    """Per-query AUPRC / FPR95 / AUROC (percent), the level used and the object ranked first."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for col in ("query", "AUPRC %", "FPR95 %", "AUROC %", "level", "ranked first"):
        table.add_column(col, justify="left" if col in ("query", "level", "ranked first") else "right")
    for text, m in per_query.items():
        table.add_row(text, _fmt(m.get("auprc")), _fmt(m.get("fpr95")), _fmt(m.get("auroc")), m.get("level", ""),
                      str(m.get("top_object", "-")))
    table.add_row("mean (object labels)", _fmt(mean.get("auprc")), _fmt(mean.get("fpr95")), _fmt(mean.get("auroc")),
                  "", "", style="bold")
    Console(width=110).print(table)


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
    ma, mb = a["mean"], b["mean"]
    table.add_row("mean (object labels)", _fmt(ma.get("auprc")), _fmt(mb.get("auprc")), _fmt(ma.get("fpr95")),
                  _fmt(mb.get("fpr95")), _fmt(ma.get("auroc")), _fmt(mb.get("auroc")), "", "", style="bold")
    console = Console(width=140)
    console.print(table)
    console.print(f"integration - no integration (object labels): {100 * (ma['auprc'] - mb['auprc']):+.1f} AUPRC "
                  f"points, {100 * (ma['fpr95'] - mb['fpr95']):+.1f} FPR95 points")
    firsts = [(t, m.get("ranked_first")) for t, m in a["queries"].items() if m.get("kind") != "label"]
    if firsts:
        console.print("custom queries ranking the right object first (with integration): "
                      + ", ".join(f"{t}: {'yes' if ok else 'no'}" for t, ok in firsts))


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 3:
        print("usage: python -m ros2_opennerf.reporting WITH/metrics.json WITHOUT/metrics.json", file=sys.stderr)
        sys.exit(2)
    print_comparison(sys.argv[1], sys.argv[2])
