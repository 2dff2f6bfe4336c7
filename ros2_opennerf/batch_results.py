"""What one replay of ``opennerf batch`` produced, read back from its output folder and its log: frames, steps,
training time, each query's found / score and (with --eval) the metrics."""

from __future__ import annotations

import json
from pathlib import Path


def read_replay_results(run_dir: Path, replay_output: str) -> dict:
    """Frames, steps, training time, query answers and (with --eval) metrics from what replay wrote.

    Replay prints one JSON line ``{"summary": {...}}`` last; ``metrics.json`` holds the metrics and ``answers.json``
    each query's answer (``{"answers": {TEXT: {"found", "score", ...}}}``). ``found`` / ``score`` are taken from
    the first of metrics.json's queries, answers.json, and ``"answers"`` / ``"queries"`` of replay's JSON line that
    has them (a dict keyed by text or a list of objects with ``text``); a query none of them answers has both null.
    """
    line = _last_json_line(replay_output)
    summary = line.get("summary", {}) if isinstance(line.get("summary"), dict) else {}
    out: dict = {
        "frames": {"train": summary.get("train_frames"), "held_out": summary.get("held_out")},
        "steps": summary.get("steps"),
        "train_seconds": summary.get("train_seconds"),
        "queries": {},
        "metrics": None,
    }
    metrics = _read_json(run_dir / "metrics.json")
    answer_sources = [_read_json(run_dir / "answers.json"), line.get("answers"), line.get("queries")]
    if isinstance(metrics, dict):
        per_query = metrics.get("queries", {}) if isinstance(metrics.get("queries"), dict) else {}
        out["metrics"] = {
            "mean": metrics.get("mean"),
            "queries": {text: {k: m.get(k) for k in ("auprc", "fpr95", "auroc", "level") if k in m}
                        for text, m in per_query.items() if isinstance(m, dict)},
        }
        answer_sources.insert(0, per_query)
    for answers in answer_sources:
        for text, answer in _answers_by_text(answers):
            entry = out["queries"].setdefault(text, {"found": None, "score": None})
            for key in ("found", "score"):
                if entry[key] is None and answer.get(key) is not None:
                    entry[key] = answer[key]
    return out


def _answers_by_text(answers) -> list[tuple[str, dict]]:
    """(text, answer) pairs of ``{TEXT: {...}}``, ``[{"text": TEXT, ...}]`` or either under ``"answers"``."""
    if isinstance(answers, dict) and isinstance(answers.get("answers"), (dict, list)):
        answers = answers["answers"]
    if isinstance(answers, dict):
        pairs = answers.items()
    elif isinstance(answers, list):
        pairs = [(item.get("text", item.get("query")), item) for item in answers if isinstance(item, dict)]
    else:
        return []
    return [(text, answer) for text, answer in pairs if isinstance(text, str) and isinstance(answer, dict)]


def _last_json_line(text: str) -> dict:
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{") and line.endswith("}"):
            try:
                value = json.loads(line)
            except ValueError:
                continue
            if isinstance(value, dict):
                return value
    return {}


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
