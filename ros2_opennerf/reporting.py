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
    table.add_row("mean", _fmt(mean.get("auprc")), _fmt(mean.get("fpr95")), _fmt(mean.get("auroc")), "", "",
                  style="bold")
    Console(width=110).print(table)
