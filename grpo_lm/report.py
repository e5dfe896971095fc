"""``grpo-lm report``: one self-contained HTML page of one or more runs, to read in a browser.

It reads what runs already write (``metrics.jsonl``, ``completions.jsonl``, ``summary.json``) and
writes a single file with plotly's JavaScript inlined, so it opens offline and can be mailed or
archived as it is. The page has

- a table of the runs: held-out scores before and after (LM), the last-20 mean return (classic);
- every metric of ``metrics.jsonl`` as a curve, the runs overlaid; held-out (``eval/*``) scores
  marked at each evaluation, the initial one at step 0;
- for classic-control runs, the return curves against environment steps, with the threshold;
- a completions browser: pick a run and a step and read each logged completion with its prompt,
  answer, rewards, advantage and correctness, optionally only the incorrect ones that got a positive
  advantage (the cases ``frac_pos_adv_incorrect`` counts); an environment run's completion is its
  transcript, one turn a line, coloured by who wrote it (the model, the environment, a tool).

Everything that decides what is drawn is gathered here in Python (:func:`gather`); the page's
script only lays it out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import string
import tempfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from grpo_lm.errors import ConfigError
from grpo_lm.outputs import _clean, read_jsonl  # _clean: NaN and inf as null, as the runs' own files write them

# plotly's default colorway, set per run so that one run has one colour in every panel.
COLORS = ("#636efa", "#ef553b", "#00cc96", "#ab63fa", "#ffa15a", "#19d3f3", "#ff6692", "#b6e880", "#ff97ff", "#fecb52")
# Classic mode's return columns, drawn together in one panel instead of one panel each.
RETURN_KEYS = ("return_mean_20", "episodic_return")


@dataclass
class Run:
    """One run directory as read from disk."""

    name: str
    """Its label in legends and menus: the directory's name (its path where two names collide)."""
    path: Path
    kind: Literal["lm", "classic"]
    """lm rows count ``step``; classic-control rows count ``update`` and ``env_steps``."""
    metrics: list[dict[str, Any]]
    completions: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    """summary.json; empty while the run is still going."""


def load_run(path: str | Path) -> Run:
    """Read a run directory; one that is missing, or has no metrics row, is a ConfigError naming it."""
    path = Path(path)
    if not path.is_dir():
        raise ConfigError(f"run dir {path}: no such directory; give the output_dir of a grpo-lm train or classic run")
    metrics_file = path / "metrics.jsonl"
    if not metrics_file.is_file():
        raise ConfigError(f"run dir {path}: no metrics.jsonl in it; give the output_dir of a grpo-lm train or classic run")
    rows = read_jsonl(metrics_file)
    if not rows:
        raise ConfigError(f"run dir {path}: metrics.jsonl has no complete row yet; report it once its first step is logged")
    if "update" in rows[0] and "env_steps" in rows[0]:
        kind: Literal["lm", "classic"] = "classic"
    elif "step" in rows[0]:
        kind = "lm"
    else:
        raise ConfigError(f"run dir {path}: metrics.jsonl rows have neither 'step' nor 'update'; it was not written by grpo-lm")
    completions = read_jsonl(path / "completions.jsonl") if (path / "completions.jsonl").is_file() else []
    summary: dict[str, Any] = {}
    if (path / "summary.json").is_file():
        try:
            summary = json.loads((path / "summary.json").read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"run dir {path}: summary.json is not valid JSON ({exc}); delete it or rerun") from None
    return Run(name=path.name, path=path, kind=kind, metrics=rows, completions=completions, summary=summary)


def load_runs(paths: list[str | Path]) -> list[Run]:
    """Every run, named by its directory; where two share a name (``a/run``, ``b/run``), each is named by its path as given."""
    runs = [load_run(p) for p in paths]
    names = [r.name for r in runs]
    for run in runs:
        if names.count(run.name) > 1:
            run.name = str(run.path)
    return runs


def _number(value: Any) -> float | None:
    """A plottable number, or None (a gap in the curve): JSON null, a non-number, NaN or inf."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value


def _metric_keys(runs: list[Run], x: str) -> list[str]:
    """Every numeric column of these runs' rows but the x axis, held-out (eval/*) scores first, otherwise in the rows' order.

    A column only a later run has goes after the column it follows in that run's rows, so that, say, two runs' different
    ``rewards/<fn>/mean`` sit side by side.

    >>> _metric_keys([Run("a", Path("a"), "lm", [{"step": 1, "reward": 0.5, "rewards/f/mean": 0.5, "loss": 1.0}]),
    ...               Run("b", Path("b"), "lm", [{"step": 1, "reward": 0.5, "rewards/g/mean": 0.5, "loss": 1.0, "eval/accuracy": 0.2}])],
    ...              "step")
    ['eval/accuracy', 'reward', 'rewards/g/mean', 'rewards/f/mean', 'loss']
    """
    order: list[str] = []
    for run in runs:
        seen: dict[str, None] = {}
        for row in run.metrics:
            seen.update((k, None) for k, v in row.items() if k != x and _number(v) is not None)
        at = 0  # where this run's next new column goes: after the last of its columns already placed
        for key in seen:
            if key in order:
                at = order.index(key) + 1
            else:
                order.insert(at, key)
                at += 1
    return sorted(order, key=lambda k: not k.startswith("eval/"))  # stable: the order above within each group


def _series(run: Run, x: str, key: str) -> tuple[list[Any], list[float | None]]:
    """(x, y) of one column over the rows that have it. An eval/* score starts at step 0 with summary.json's initial_eval."""
    xs, ys = [], []
    initial = run.summary.get("initial_eval") or {}
    if key.startswith("eval/") and _number(initial.get(key[len("eval/"):])) is not None:
        xs.append(0)
        ys.append(initial[key[len("eval/"):]])
    for row in run.metrics:
        if key in row and _number(row.get(x)) is not None:
            xs.append(row[x])
            ys.append(_number(row[key]))
    return xs, ys


def _panel(panel_id: str, title: str, x: str, traces: list[dict[str, Any]], shapes: list[dict[str, Any]] | None = None,
           annotations: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """One plot: plotly's traces, and the shapes (lines) and annotations (their labels) of its layout."""
    return {"id": panel_id, "title": title, "x": x, "traces": traces, "shapes": shapes or [], "annotations": annotations or []}


def metric_panels(runs: list[Run], kind: Literal["lm", "classic"]) -> list[dict[str, Any]]:
    """One panel per metric of the runs of this kind, one trace per run that has it; eval/* traces are marked at each point.

    Classic mode's return columns are left out: :func:`return_panel` draws them together."""
    x = "step" if kind == "lm" else "env_steps"
    mine = [(i, r) for i, r in enumerate(runs) if r.kind == kind]
    keys = [k for k in _metric_keys([r for _, r in mine], x) if kind == "lm" or k not in RETURN_KEYS]
    panels = []
    for key in keys:
        traces = []
        for i, run in mine:
            xs, ys = _series(run, x, key)
            if any(y is not None for y in ys):
                traces.append({"name": run.name, "x": xs, "y": ys, "mode": "lines+markers" if key.startswith("eval/") else "lines",
                               "line": {"color": COLORS[i % len(COLORS)]}})
        panels.append(_panel(f"{kind}:{key}", key, x, traces))
    return panels


def return_panel(runs: list[Run]) -> dict[str, Any] | None:
    """Classic runs' returns against env steps: the last-20 mean as a line, each update's mean return as faint points,
    and the return thresholds (from summary.json; runs of one environment share theirs) as labelled dashed lines.
    None without a classic run."""
    traces, thresholds = [], {}
    for i, run in enumerate(runs):
        if run.kind != "classic":
            continue
        color = COLORS[i % len(COLORS)]
        xs, mean20 = _series(run, "env_steps", "return_mean_20")
        traces.append({"name": run.name, "x": xs, "y": mean20, "mode": "lines", "line": {"color": color}})
        xs, per_update = _series(run, "env_steps", "episodic_return")
        traces.append({"name": f"{run.name} (each update)", "x": xs, "y": per_update, "mode": "markers",
                       "marker": {"color": color, "size": 4}, "opacity": 0.35})
        threshold = _number(run.summary.get("return_threshold"))
        if threshold is not None:
            thresholds.setdefault(threshold, []).append(str(run.summary.get("env_id")))
    shapes = [{"type": "line", "xref": "paper", "x0": 0, "x1": 1, "y0": t, "y1": t, "line": {"color": "#888", "dash": "dash", "width": 1}}
              for t in thresholds]
    labels = [{"xref": "paper", "x": 0, "y": t, "text": f"threshold {t:g} ({', '.join(dict.fromkeys(envs))})", "showarrow": False,
               "xanchor": "left", "yanchor": "bottom", "font": {"size": 10, "color": "#666"}} for t, envs in thresholds.items()]
    title = "episode return: mean of last 20 (dots: per update)"
    return _panel("classic:return", title, "env_steps", traces, shapes, labels) if traces else None


def completion_columns(rows: list[dict[str, Any]]) -> list[str]:
    """The completions table's columns: prompt, answer, completion, each reward, reward, advantage, correct (those present)."""
    present = {k for row in rows for k in row}
    rewards = sorted(k for k in present if k.startswith("rewards/"))
    return [k for k in ("prompt", "answer", "completion", *rewards, "reward", "advantage", "correct") if k in present]


def as_text(value: Any) -> Any:
    """A table cell: a conversational prompt (a list of messages) as one ``role: content`` line per message, any other
    list or dict as JSON, a number, boolean, string or null as it is.

    >>> as_text([{"role": "system", "content": "Add."}, {"role": "user", "content": "2+2="}])
    'system: Add.\\nuser: 2+2='
    """
    if isinstance(value, list) and all(isinstance(m, dict) and "role" in m for m in value):
        return "\n".join(f"{m['role']}: {m.get('content', '')}" for m in value)
    return json.dumps(value) if isinstance(value, (list, dict)) else value


def transcript_turns(turns: Any) -> list[dict[str, Any]]:
    """An environment run's ``turns`` as the page draws them: each turn's text and who wrote it (``model``,
    ``environment``, or ``tool`` for an observation that answers tool calls).

    >>> transcript_turns([{"role": "model", "text": "<tool>add(1,2)</tool>"}, {"role": "environment", "text": "[3]", "tool": True}])
    [{'role': 'model', 'text': '<tool>add(1,2)</tool>'}, {'role': 'tool', 'text': '[3]'}]
    """
    return [{"role": "tool" if t.get("tool") else str(t.get("role")), "text": str(t.get("text", ""))} for t in turns or [] if isinstance(t, dict)]


def completions_by_step(run: Run) -> dict[str, Any] | None:
    """A run's logged completions grouped by step (keys are strings: JSON's), with the table's columns; None if it logged none."""
    if not run.completions:
        return None
    steps: dict[str, list[dict[str, Any]]] = {}
    for row in run.completions:
        # An episode's turns stay structured: the page lays its transcript out one turn a line, coloured by who wrote it.
        steps.setdefault(str(row.get("step")), []).append({k: transcript_turns(v) if k == "turns" else as_text(v)
                                                           for k, v in row.items() if k != "step"})
    return {"run": run.name, "columns": completion_columns(run.completions), "steps": steps}


def _fmt(value: Any, digits: int = 3) -> str:
    number = _number(value)
    return "n/a" if number is None else f"{number:.{digits}f}"


def run_summary(run: Run) -> dict[str, Any]:
    """The runs table's row: what the run is and how it ended, from summary.json and the last metrics row."""
    s, last = run.summary, run.metrics[-1]
    if run.kind == "classic":
        row = {"run": run.name, "kind": "classic", "progress": f"{last['env_steps']} env steps, {last['update']} updates"}
        if not s:
            return {**row, "what": "", "result": "running (no summary.json yet)"}
        threshold = _number(s.get("return_threshold"))
        result = f"last-20 mean return {_fmt(s.get('final_return_mean'), 1)}" + (f" (threshold {threshold:g})" if threshold is not None else "")
        return {**row, "what": f"{s.get('algo')} on {s.get('env_id')}", "result": result}
    row = {"run": run.name, "kind": "lm", "progress": f"step {last['step']}, {last.get('completions_sampled')} completions"}
    if not s:
        return {**row, "what": "", "result": "running (no summary.json yet)"}
    before, after = s.get("initial_eval") or {}, s.get("final_eval") or {}
    # the headline metric of the run's own last line (older summaries have no "headline")
    metric = s.get("headline") or ("accuracy" if "accuracy" in after else "reward_mean")
    config = s.get("config") or {}
    data = s.get("data") or config.get("dataset_name") or config.get("task")
    result = (f"held-out {metric} {_fmt(before.get(metric))} -> {_fmt(after.get(metric))}" if s.get("final_eval") is not None
              else "no held-out evaluation")
    return {**row, "what": f"{', '.join(s.get('rewards') or [])} on {data}", "result": result}


def gather(runs: list[Run]) -> dict[str, Any]:
    """Everything the page draws, as JSON-ready data: the headline panels (held-out scores, returns) at the top, then the
    completions, then every other metric, so that what a reader looks for first needs no scrolling."""
    lm, classic = metric_panels(runs, "lm"), metric_panels(runs, "classic")
    returns = return_panel(runs)
    return {
        "runs": [run_summary(r) for r in runs],
        "headline": [p for p in lm if p["title"].startswith("eval/")] + ([returns] if returns else []),
        "completions": [c for c in map(completions_by_step, runs) if c is not None],
        "metrics": [
            {"title": "Training metrics of the LM runs, against step", "panels": [p for p in lm if not p["title"].startswith("eval/")]},
            {"title": "Metrics of the classic-control runs, against environment steps", "panels": classic},
        ],
    }


def script_json(data: Any) -> str:
    """JSON safe inside a <script> element: a completion's text cannot close it (``</script>``) or open a comment (``<!--``).

    ``<``, ``>`` and ``&`` only occur inside JSON strings, where their \\u escapes mean the same characters.

    >>> script_json({"completion": "</script><b>"})
    '{"completion": "\\\\u003c/script\\\\u003e\\\\u003cb\\\\u003e"}'
    """
    text = json.dumps(_clean(data), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def render(runs: list[Run]) -> str:
    """The page's HTML, plotly's JavaScript inlined."""
    from plotly.offline import get_plotlyjs

    template = string.Template((resources.files("grpo_lm") / "report_template.html").read_text(encoding="utf-8"))
    title = "grpo-lm report: " + ", ".join(r.name for r in runs)
    escaped_title = title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return template.substitute(title=escaped_title, plotly_js=get_plotlyjs(), data=script_json(gather(runs)))


def write_report(paths: list[str | Path], output: str | Path) -> Path:
    """Read the runs, then write the page atomically (every run is read before anything is written)."""
    runs = load_runs(paths)
    output = Path(output)
    if output.is_dir():
        raise ConfigError(f"--output {output}: is a directory; give the HTML file to write, e.g. {output / 'report.html'}")
    if not output.parent.is_dir():
        raise ConfigError(f"--output {output}: the directory {output.parent} does not exist; create it or write elsewhere")
    html = render(runs)
    fd, tmp = tempfile.mkstemp(dir=output.parent, prefix=f".{output.name}.")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(html)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the page from the other users it is written for
    os.replace(tmp, output)
    return output


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="grpo-lm report", description="Write one self-contained HTML page (no network needed) of the "
                                     "runs' metrics curves, return curves (classic control) and logged completions.")
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="output_dir of a grpo-lm train or classic run (finished or not)")
    parser.add_argument("--output", default="report.html", help="the HTML file to write (default: report.html)")
    args = parser.parse_args(argv)
    path = write_report(args.run_dirs, args.output)
    print(f"Report of {len(args.run_dirs)} run(s) written to {path} ({path.stat().st_size / 2**20:.1f} MiB); open it in a browser")
    return 0
