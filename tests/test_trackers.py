"""report_to in both modes, launched as users launch it (the console script), and read back from where each tracker wrote.

TensorBoard through its own event reader (``EventAccumulator``), its completions text rendered by TensorBoard's
markdown renderer; wandb from its offline run files (the ``.wandb`` record log, and the table file it names);
trackio from its local store through its storage API. Every number of every metrics.jsonl row, and every
completions.jsonl row, must be there at its step. A tracker whose package is missing stops either mode with one
line, exit 2, before the run directory exists.

Each run gets its own HOME and TRACKIO_DIR, so no test writes to the user's home (wandb keeps logs there,
trackio its store) and WANDB_MODE is unset, so wandb's offline default is what is tested.
"""

from __future__ import annotations

import html.parser
import importlib.util
import json
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from grpo_lm.trackers import TRACKER_PACKAGES

CLI = str(Path(sys.executable).with_name("grpo-lm"))
TRACKERS = ("tensorboard", "wandb", "trackio")
LM_ARGS = ["--max_steps", "3", "--num_eval_prompts", "4"]
CLASSIC_ARGS = ["--total_timesteps", "1500", "--progress", "false"]


def needs(tracker: str) -> Any:
    """Skip, with the reason shown, where the tracker's package is not installed (CI's dev extras install all three)."""
    missing = importlib.util.find_spec(TRACKER_PACKAGES[tracker]) is None
    return pytest.param(tracker, marks=pytest.mark.skipif(missing, reason=f"report_to {tracker} needs '{TRACKER_PACKAGES[tracker]}' installed"))


def run_env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("WANDB_", "TRACKIO_"))}
    env.update(HOME=str(tmp_path / "home"), TRACKIO_DIR=str(tmp_path / "trackio"), OMP_NUM_THREADS="1")
    return env


def launch(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    done = subprocess.run([CLI, *args], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# ----------------------------------------------------------------------------------- readers ----
class _Cells(html.parser.HTMLParser):
    """The rows of the HTML tables TensorBoard shows, each a list of cell texts (<br> read back as a newline)."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self.cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: Any) -> None:
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self.cell = []
        elif tag == "br" and self.cell is not None:
            self.cell.append("\n")

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self.cell is not None:
            self.rows[-1].append("".join(self.cell))
            self.cell = None

    def handle_data(self, data: str) -> None:
        if self.cell is not None:
            self.cell.append(data)


def read_tensorboard(out: Path) -> tuple[dict[int, dict[str, float]], dict[int, list[list[str]]], str]:
    """Scalars by step, the completions tables by step as TensorBoard renders them (header row first), and the config text."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugin_util import markdown_to_safe_html

    events = EventAccumulator(str(out / "tensorboard"), size_guidance={"scalars": 0, "tensors": 0})
    events.Reload()
    scalars: dict[int, dict[str, float]] = {}
    for tag in events.Tags()["scalars"]:
        for event in events.Scalars(tag):
            scalars.setdefault(event.step, {})[tag] = event.value
    texts = {tag: {e.step: e.tensor_proto.string_val[0].decode() for e in events.Tensors(tag)} for tag in events.Tags()["tensors"]}
    tables = {}
    for step, text in texts.get("completions/text_summary", {}).items():
        parser = _Cells()
        parser.feed(markdown_to_safe_html(text))
        tables[step] = parser.rows
    return scalars, tables, next(iter(texts["config/text_summary"].values()))


def wandb_records(path: Path) -> list[Any]:
    """The records of a .wandb file: wandb's LevelDB-style log (a 7-byte header, then 32 KiB blocks of chunked records)."""
    from wandb.proto import wandb_internal_pb2

    data, block, records, chunks = path.read_bytes(), 32768, [], []
    assert data[:7] == struct.pack("<4sHB", b":W&B", 0xBEE1, 0), data[:7]
    pos = 7
    while pos + 7 <= len(data):
        left = block - pos % block
        _crc, length, kind = struct.unpack("<IHB", data[pos:pos + 7]) if left >= 7 else (0, 0, 0)
        if kind == 0:  # the rest of a block, too short for a chunk header: padding
            pos += left
            continue
        chunks.append(data[pos + 7:pos + 7 + length])
        pos += 7 + length
        if kind in (1, 4):  # a whole record, or the last chunk of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(b"".join(chunks))
            records.append(record)
            chunks = []
    return records


def read_wandb(out: Path) -> tuple[dict[int, dict[str, Any]], dict[int, list[dict[str, Any]]], Any]:
    """Scalars by step (wandb's own _keys dropped), the completions tables by step (from the table files they name), and the run record."""
    (run_dir,) = (out / "wandb").glob("offline-run-*")  # offline: WANDB_MODE was not set
    records = wandb_records(next(run_dir.glob("run-*.wandb")))
    history: dict[int, dict[str, Any]] = {}
    for record in records:
        if record.WhichOneof("record_type") != "history":
            continue
        values: dict[str, Any] = {}
        for item in record.history.item:
            key, *field = [item.key] if item.key else list(item.nested_key)
            if field:  # a media value (the table) is a dict of its fields: its file's path, size, ...
                values.setdefault(key, {})[field[0]] = json.loads(item.value_json)
            else:
                values[key] = json.loads(item.value_json)
        history.setdefault(values.pop("_step"), {}).update({k: v for k, v in values.items() if not k.startswith("_")})
    tables = {}
    for step, values in history.items():
        if "completions" in values:
            media = values.pop("completions")
            assert media["_type"] == "table-file"
            table = json.loads((run_dir / "files" / media["path"]).read_text())
            tables[step] = [dict(zip(table["columns"], row)) for row in table["data"]]
    (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    return {step: values for step, values in history.items() if values}, tables, run


READ_TRACKIO = """
import json, sys
from trackio.sqlite_storage import SQLiteStorage
project, name = sys.argv[1:]
print(json.dumps({"runs": SQLiteStorage.get_runs(project), "logs": SQLiteStorage.get_logs(project, name),
                  "config": SQLiteStorage.get_run_config(project, name)}))
"""


def read_trackio(env: dict[str, str], name: str) -> dict[str, Any]:
    """The run's logs and config from trackio's local store (TRACKIO_DIR), read by trackio's storage API."""
    done = subprocess.run([sys.executable, "-c", READ_TRACKIO, "grpo-lm", name], capture_output=True, text=True, env=env, check=True)
    return json.loads(done.stdout)


def logged(tracker: str, out: Path, env: dict[str, str]) -> tuple[dict[int, dict[str, float]], dict[int, Any], Any]:
    """What ``tracker`` holds for the run in ``out``: scalars by step, completions tables by step, and its record of the config."""
    if tracker == "tensorboard":
        return read_tensorboard(out)
    if tracker == "wandb":
        scalars, tables, run = read_wandb(out)
        assert (run.project, run.display_name) == ("grpo-lm", out.name)
        return scalars, tables, {item.key: json.loads(item.value_json) for item in run.config.update}
    store = read_trackio(env, out.name)
    assert store["runs"] == [out.name]
    scalars, tables = {}, {}
    for entry in store["logs"]:
        step = entry.pop("step")
        entry.pop("timestamp")
        if "completions" in entry:
            assert entry["completions"]["_type"] == "trackio.table"
            tables[step] = entry.pop("completions")["_value"]
        if entry:
            scalars.setdefault(step, {}).update(entry)
    return scalars, tables, store["config"]


def tb_cell(value: Any) -> str:
    """How the completions text shows a value: floats to 4 significant digits, None as an empty cell."""
    return "" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value)


def assert_scalars(got: dict[int, dict[str, float]], rows: list[dict[str, Any]], step_key: str, tracker: str) -> None:
    """Each row's numbers at the row's ``step_key``; None (a metric with no value that step) is not sent, nor ``step``, the tracker's own."""
    want = {row[step_key]: {k: v for k, v in row.items() if k != "step" and isinstance(v, (int, float))} for row in rows}
    assert sorted(got) == sorted(want), (sorted(got), sorted(want))
    for step, values in want.items():
        assert set(got[step]) == set(values), (step, set(got[step]) ^ set(values))
        # TensorBoard stores float32; wandb and trackio keep the float64 JSON value.
        assert got[step] == pytest.approx(values, rel=1e-6 if tracker == "tensorboard" else 1e-12), step


# ------------------------------------------------------------------------------------- tests ----
@pytest.mark.parametrize("tracker", [needs(t) for t in TRACKERS])
def test_lm_mode_sends_every_metrics_row_and_each_completions_sample_to_the_tracker(tmp_path, tiny_model_dir, tracker):
    """grpo-lm train --report_to TRACKER with default logging: each metrics.jsonl row's numbers at its step, and the
    completions table (prompt, completion, each reward, advantage, correct) at each completion-logging step."""
    out, env = tmp_path / "run", run_env(tmp_path)
    launch(["train", "--model_name_or_path", str(tiny_model_dir), "--report_to", tracker, "--output_dir", str(out), *LM_ARGS], env)
    rows, completions = jsonl(out / "metrics.jsonl"), jsonl(out / "completions.jsonl")
    scalars, tables, config = logged(tracker, out, env)
    assert_scalars(scalars, rows, "step", tracker)
    assert {"reward", "loss", "eval/accuracy", "rewards/exact_match/mean"} <= set(scalars[3])
    by_step: dict[int, list[dict[str, Any]]] = {}
    for row in completions:
        by_step.setdefault(row["step"], []).append(row)
    assert sorted(tables) == sorted(by_step) == [1, 3]  # the first step and the last (log_completions_steps 100)
    columns = ["step", "prompt", "completion", "answer", "rewards/exact_match", "reward", "advantage", "correct"]
    for step, want in by_step.items():
        assert len(want) == 8 and list(want[0]) == columns
        if tracker == "tensorboard":
            header, *cells = tables[step]
            assert header == columns and cells == [[tb_cell(v) for v in row.values()] for row in want], step
        else:
            assert tables[step] == want, step
    if tracker == "tensorboard":
        assert json.loads(config.strip("`\n"))["report_to"] == "tensorboard"
    else:
        assert (config["report_to"], config["max_steps"]) == (tracker, 3)


@pytest.mark.parametrize("tracker", [needs(t) for t in TRACKERS])
def test_classic_mode_sends_every_metrics_row_to_the_tracker_at_its_env_steps(tmp_path, tracker):
    out, env = tmp_path / "run", run_env(tmp_path)
    launch(["classic", "--report_to", tracker, "--output_dir", str(out), *CLASSIC_ARGS], env)
    rows = jsonl(out / "metrics.jsonl")
    assert len(rows) > 3
    scalars, tables, config = logged(tracker, out, env)
    assert_scalars(scalars, rows, "env_steps", tracker)  # at env_steps, learning_curve.png's axis
    assert tables == {}
    assert (json.loads(config.strip("`\n")) if tracker == "tensorboard" else config)["env_id"] == "CartPole-v1"


# Each tracker in classic mode, whose start-up is the lighter, and LM mode once: both call the one check_tracker.
@pytest.mark.parametrize(("mode", "tracker"), [*[("classic", t) for t in TRACKERS], ("train", "wandb")])
def test_a_tracker_whose_package_is_missing_stops_the_run_with_one_line_before_anything_is_written(tmp_path, tiny_model_dir, mode, tracker):
    """The package is hidden from the run (a sitecustomize sets its sys.modules entry to None, so find_spec and import fail
    as if it were not installed): exit 2, one line naming the package and the fix, and no run directory."""
    shim = tmp_path / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text(f"import sys\nsys.modules[{TRACKER_PACKAGES[tracker]!r}] = None\n")
    env = run_env(tmp_path)
    env["PYTHONPATH"] = os.pathsep.join([str(shim), *filter(None, [env.get("PYTHONPATH")])])
    out = tmp_path / "run"
    args = ["--model_name_or_path", str(tiny_model_dir), *LM_ARGS] if mode == "train" else CLASSIC_ARGS
    done = subprocess.run([CLI, mode, *args, "--report_to", tracker, "--output_dir", str(out)], capture_output=True, text=True, env=env,
                          timeout=600)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    package = TRACKER_PACKAGES[tracker]
    assert done.stderr.strip().endswith(f"report_to: {tracker} needs the '{package}' package, which is not installed; "
                                        f"pip install {package}, or set report_to: none"), done.stderr
    assert not out.exists()


@pytest.mark.parametrize("tracker", [needs("wandb")])
def test_wandb_online_without_a_login_stops_with_one_line_and_leaves_no_run(tmp_path, tracker):
    """WANDB_MODE=online with no API key (a fresh HOME): one line naming the fix, exit 2, and no file that marks a run, so the
    same command runs once the user logs in or unsets WANDB_MODE."""
    out, env = tmp_path / "run", run_env(tmp_path) | {"WANDB_MODE": "online"}
    done = subprocess.run([CLI, "classic", "--report_to", tracker, "--output_dir", str(out), *CLASSIC_ARGS], capture_output=True,
                          text=True, env=env, timeout=600)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert done.stderr.strip().endswith("report_to: wandb could not start its run (No API key configured. Use `wandb login` to log in); "
                                        "log in with `wandb login`, or unset WANDB_MODE to log offline"), done.stderr
    from grpo_lm.classic.trainer import RUN_FILES

    assert not [name for name in RUN_FILES if (out / name).exists()]


def test_a_conversation_and_markdown_characters_survive_tensorboards_table(tmp_path):
    """A conversational prompt is one cell of 'role: content' lines; a completion holding |, <, > and a newline reads back
    as written (escaped for the markdown table and the HTML sanitiser, the newline as <br>)."""
    pytest.importorskip("tensorboard", reason="report_to tensorboard needs 'tensorboard' installed")
    from grpo_lm.trackers import start_tracker

    conversation = [{"role": "system", "content": "Be brief."}, {"role": "user", "content": "What is 2+2?"}]
    rows = [{"step": 4, "prompt": conversation, "completion": "a|b <i>4</i>\n&", "rewards/f": None, "advantage": 0.123456, "correct": True}]
    tracker = start_tracker("tensorboard", tmp_path, {})
    tracker.log_completions(rows, step=4)
    tracker.finish()
    _, tables, _ = read_tensorboard(tmp_path)
    assert tables == {4: [["step", "prompt", "completion", "rewards/f", "advantage", "correct"],
                          ["4", "system: Be brief.\nuser: What is 2+2?", "a|b <i>4</i>\n&", "", "0.1235", "True"]]}


RESUMED_TRACKIO = """
import sys
from pathlib import Path
from grpo_lm.trackers import start_tracker
out = Path(sys.argv[1])
first = start_tracker("trackio", out, {})
for step in (1, 2, 3):
    first.log({"loss": float(step)}, step=step)
first.finish()
resumed = start_tracker("trackio", out, {}, resume_step=2)
resumed.log({"loss": 30.0}, step=3)
resumed.finish()
"""


@pytest.mark.parametrize("tracker", [needs("tensorboard"), needs("trackio")])
def test_a_resumed_run_continues_the_trackers_run(tmp_path, tracker):
    """Resumed from step 2's checkpoint, the run logs step 3 again. TensorBoard purges the first run's step 3, so each step
    shows once, the resumed value at 3; trackio continues the run of the same name (one run, not two)."""
    out = tmp_path / "run"
    if tracker == "tensorboard":
        from grpo_lm.trackers import start_tracker

        first = start_tracker("tensorboard", out, {})
        for step in (1, 2, 3):
            first.log({"loss": float(step)}, step=step)
        first.finish()
        resumed = start_tracker("tensorboard", out, {}, resume_step=2)
        resumed.log({"loss": 30.0}, step=3)
        resumed.finish()
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        events = EventAccumulator(str(out / "tensorboard"))
        events.Reload()
        assert [(e.step, e.value) for e in events.Scalars("loss")] == [(1, 1.0), (2, 2.0), (3, 30.0)]
    else:
        env = run_env(tmp_path)
        subprocess.run([sys.executable, "-c", RESUMED_TRACKIO, str(out)], env=env, check=True, capture_output=True)
        store = read_trackio(env, out.name)
        assert store["runs"] == ["run"]
        assert [(entry["step"], entry["loss"]) for entry in store["logs"]] == [(1, 1.0), (2, 2.0), (3, 3.0), (3, 30.0)]
