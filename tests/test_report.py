"""``grpo-lm report``: what it gathers from real runs, its one-line refusals, and the page as headless Chromium draws it.

The runs are made here with the console script, as users make them, on the untrained tiny model: an LM
run with the task's reward (exact_match), one that adds format_regex rewarding any digit (so that
wrong answers get positive advantages, the cases the completions filter is for), and a short
classic-control run.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from grpo_lm.errors import ConfigError
from grpo_lm.outputs import read_jsonl
from grpo_lm.report import gather, load_runs, render

CLI = str(Path(sys.executable).with_name("grpo-lm"))


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CLI, *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_model_dir) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("report_runs")
    lm = ["train", "--model_name_or_path", str(tiny_model_dir), "--max_steps", "4", "--eval_steps", "2", "--log_completions_steps", "2",
          "--num_eval_prompts", "16", "--max_completion_length", "6"]
    commands = {
        "exact": [*lm, "--output_dir", str(root / "exact")],
        "graded": [*lm, "--reward_funcs", "exact_match,format_regex", "--reward_kwargs", '{"format_regex": {"pattern": "[0-9]"}}',
                   "--output_dir", str(root / "graded")],
        "cartpole": ["classic", "--total_timesteps", "1500", "--progress", "false", "--output_dir", str(root / "cartpole")],
    }
    # At once: most of a short run is starting Python and importing torch.
    procs = {name: subprocess.Popen([CLI, *command], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, command in commands.items()}
    for name, proc in procs.items():
        _, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{name}: {stderr}"
    return {name: root / name for name in commands}


def numeric_keys(rows: list[dict[str, Any]], x: str) -> set[str]:
    return {k for r in rows for k, v in r.items() if k != x and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}


def expected_traces(runs: dict[str, Path]) -> dict[str, int]:
    """Panel id -> number of traces, from the run files alone: one panel per metric of each kind, a trace per run that logged it."""
    expected: dict[str, int] = {}
    for name, path in runs.items():
        rows = read_jsonl(path / "metrics.jsonl")
        kind, x = ("classic", "env_steps") if name == "cartpole" else ("lm", "step")
        for key in numeric_keys(rows, x) - ({"episodic_return", "return_mean_20"} if kind == "classic" else set()):
            expected[f"{kind}:{key}"] = expected.get(f"{kind}:{key}", 0) + 1
    expected["classic:return"] = 2  # the last-20 mean and each update's mean return of the one classic run
    return expected


def all_panels(data: dict[str, Any]) -> list[dict[str, Any]]:
    return data["headline"] + [p for section in data["metrics"] for p in section["panels"]]


def test_gather_draws_every_metric_of_every_run(runs):
    data = gather(load_runs([runs["exact"], runs["graded"], runs["cartpole"]]))
    panels = {p["id"]: p for p in all_panels(data)}
    assert {k: len(p["traces"]) for k, p in panels.items()} == expected_traces(runs)
    # Held-out scores lead, each starting at step 0 with summary.json's initial evaluation, then one point per evaluation.
    assert [p["id"] for p in data["headline"]][0] == "lm:eval/accuracy" and data["headline"][-1]["id"] == "classic:return"
    for name in ("exact", "graded"):
        summary = json.loads((runs[name] / "summary.json").read_text())
        trace = next(t for t in panels["lm:eval/accuracy"]["traces"] if t["name"] == name)
        evals = [r for r in read_jsonl(runs[name] / "metrics.jsonl") if "eval/accuracy" in r]
        assert trace["x"] == [0] + [r["step"] for r in evals] == [0, 2, 4]
        assert trace["y"] == [summary["initial_eval"]["accuracy"]] + [r["eval/accuracy"] for r in evals]
        assert trace["mode"] == "lines+markers"
        reward = next(t for t in panels["lm:reward"]["traces"] if t["name"] == name)
        assert reward["y"] == [r["reward"] for r in read_jsonl(runs[name] / "metrics.jsonl")] and reward["mode"] == "lines"
    rows = read_jsonl(runs["cartpole"] / "metrics.jsonl")
    mean20, per_update = panels["classic:return"]["traces"]
    assert mean20["x"] == [r["env_steps"] for r in rows] and mean20["y"] == [r["return_mean_20"] for r in rows]
    assert per_update["y"] == [r["episodic_return"] for r in rows]
    assert [s["y0"] for s in panels["classic:return"]["shapes"]] == [475.0]  # CartPole-v1's threshold, from summary.json
    # A run's colour is the same in every panel.
    assert len({t["line"]["color"] for p in panels.values() for t in p["traces"] if t["name"] == "graded"}) == 1


def test_gather_groups_completions_by_step(runs):
    data = gather(load_runs([runs["graded"], runs["cartpole"]]))
    [log] = data["completions"]  # the classic run logs none
    rows = read_jsonl(runs["graded"] / "completions.jsonl")
    assert log["run"] == "graded"
    assert log["columns"] == ["prompt", "answer", "completion", "rewards/exact_match", "rewards/format_regex", "reward", "advantage", "correct"]
    assert {s: len(v) for s, v in log["steps"].items()} == {str(s): sum(r["step"] == s for r in rows) for s in (1, 2, 4)}
    assert log["steps"]["4"] == [{k: v for k, v in r.items() if k != "step"} for r in rows if r["step"] == 4]
    assert [r["run"] for r in data["runs"]] == ["graded", "cartpole"]
    assert data["runs"][0]["result"].startswith("held-out accuracy ") and data["runs"][1]["what"] == "grpo on CartPole-v1"


def test_runs_with_one_name_are_told_apart_by_path(runs, tmp_path):
    twin = tmp_path / "elsewhere" / "graded"
    shutil.copytree(runs["graded"], twin, ignore=shutil.ignore_patterns("final"))
    assert [r.name for r in load_runs([runs["graded"], twin])] == [str(runs["graded"]), str(twin)]


def test_completion_text_cannot_break_out_of_the_page(runs, tmp_path):
    """A completion is model output: markup in it stays text, and cannot end the data's <script> element."""
    run = tmp_path / "hostile"
    shutil.copytree(runs["graded"], run, ignore=shutil.ignore_patterns("final"))
    evil = '</script><script>document.title="owned"</script><!-- & </SCRIPT>'
    rows = read_jsonl(run / "completions.jsonl")
    rows[0]["completion"] = evil
    (run / "completions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    html = render(load_runs([run]))
    data = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', html, re.S).group(1)
    assert json.loads(data)["completions"][0]["steps"]["1"][0]["completion"] == evil
    assert "<" not in data and ">" not in data
    assert "<script src" not in html and "<link" not in html  # nothing is fetched: the page works offline


@pytest.fixture(scope="module")
def page(runs, tmp_path_factory) -> Path:
    """The report of the three runs, written by the console script."""
    out = tmp_path_factory.mktemp("report") / "report.html"
    done = run_cli("report", str(runs["graded"]), str(runs["exact"]), str(runs["cartpole"]), "--output", str(out))
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"Report of 3 run(s) written to {out}")
    return out


def test_cli_writes_one_page_readable_by_all(page):
    html = page.read_text()
    assert html.startswith("<!DOCTYPE html>") and "<title>grpo-lm report: graded, exact, cartpole</title>" in html
    assert page.stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize("name, contents, message", [
    ("missing", None, "no such directory"),
    ("empty", {}, "no metrics.jsonl in it"),
    ("torn", {"metrics.jsonl": '{"step": 1, "rew'}, "metrics.jsonl has no complete row yet"),  # killed before its first line ended
    ("other", {"metrics.jsonl": '{"epoch": 1}\n'}, "metrics.jsonl rows have neither 'step' nor 'update'"),
])
def test_a_dir_that_is_not_a_run_is_named(tmp_path, name, contents, message):
    bad = tmp_path / name
    if contents is not None:
        bad.mkdir()
        for file, text in contents.items():
            (bad / file).write_text(text)
    with pytest.raises(ConfigError, match=re.escape(f"run dir {bad}: {message}")):
        load_runs([bad])


def test_cli_refuses_with_one_line_and_keeps_the_report_there(runs, tmp_path):
    """Exit 2, one line naming the directory, and the report already there left as it was (every run is read first)."""
    out = tmp_path / "report.html"
    out.write_text("the previous report")
    done = run_cli("report", str(runs["exact"]), str(tmp_path / "missing"), "--output", str(out))
    assert done.returncode == 2, done.stderr
    assert done.stderr == f"grpo-lm report: error: run dir {tmp_path / 'missing'}: no such directory; give the output_dir of a grpo-lm train " \
        "or classic run\n"
    assert out.read_text() == "the previous report" and done.stdout == ""


# ------------------------------------------------------------------------ in the browser ----

@pytest.fixture(scope="module")
def browser():
    """Headless Chromium driven by selenium; skipped, saying what to install, where Chromium is not installed."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed: pip install -e '.[dev]'")
    chromium, driver_path = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver_path is None:
        pytest.skip("headless Chromium is not installed: apt-get install chromium chromium-driver")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1600"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=driver_path))
    yield driver
    driver.quit()


def test_the_page_draws_every_curve_and_filters_the_completions(browser, runs, page):  # browser first: a skip makes no run
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    browser.get(page.as_uri())
    severe = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert severe == [], severe
    # Every panel is a plotly plot holding one trace per run that logged its metric, each trace drawn in the SVG.
    drawn = browser.execute_script("""return Array.from(document.querySelectorAll('.panel')).map(p => {
        const plot = p.querySelector('.js-plotly-plot');
        return [p.dataset.panel, plot.data.length, plot.querySelectorAll('.scatterlayer .trace').length]; });""")
    assert {panel: traces for panel, traces, _ in drawn} == expected_traces(runs)
    assert all(traces == in_svg for _, traces, in_svg in drawn), drawn

    rows = read_jsonl(runs["graded"] / "completions.jsonl")
    bad = [r for r in rows if r["correct"] is False and r["advantage"] > 0]
    step = next(s for s in (1, 2, 4) if 0 < sum(r["step"] == s for r in bad) < sum(r["step"] == s for r in rows))
    assert Select(browser.find_element(By.ID, "completions-run")).first_selected_option.text == "graded"
    Select(browser.find_element(By.ID, "completions-step")).select_by_value(str(step))

    def shown() -> list[dict[str, str]]:
        columns = [th.text for th in browser.find_elements(By.CSS_SELECTOR, "#completions-table thead th")]
        return [dict(zip(columns, [td.text for td in tr.find_elements(By.TAG_NAME, "td")]))
                for tr in browser.find_elements(By.CSS_SELECTOR, "#completions-table tbody tr")]

    def expected(rows: list[dict[str, Any]]) -> list[dict[str, str]]:
        """A row as the table shows it: numbers to 3 decimals (integers as such), booleans as yes/no (selenium strips the text)."""
        def text(v: Any) -> str:
            if isinstance(v, bool):
                return "yes" if v else "no"
            if isinstance(v, (int, float)):
                return str(int(v)) if float(v).is_integer() else f"{v:.3f}"
            return str(v).strip()

        return [{k: text(r[k]) for k in ("prompt", "answer", "completion", "rewards/exact_match", "rewards/format_regex", "reward",
                                         "advantage", "correct")} for r in rows]

    at_step = [r for r in rows if r["step"] == step]
    assert shown() == expected(at_step)
    browser.find_element(By.ID, "filter-pos-adv-incorrect").click()
    only = [r for r in bad if r["step"] == step]
    assert shown() == expected(only) and 0 < len(only) < len(at_step)
    assert browser.find_element(By.ID, "completions-count").text.startswith(f"{len(only)} of {len(at_step)} completions logged at step {step}")
    assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []


ECHO_TOOLS = '''
from grpo_lm.lm.environments import ToolEnvironment


class Echo(ToolEnvironment):
    """Every turn is observed as a tool result, 'ok;', until a turn with a 7 in it."""

    def step(self, text):
        self.tool_calls += 1
        return "ok;", 0.0, "7" in text
'''


def test_an_environment_runs_transcript_shows_its_turns_marked(browser, tiny_model_dir, sevens_jsonl, tmp_path):
    env = tmp_path / "echo.py"
    env.write_text(ECHO_TOOLS)
    out = tmp_path / "episodes"
    done = run_cli("train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--environment", f"{env}:Echo",
                   "--output_dir", str(out), "--max_steps", "2", "--num_generations", "4", "--prompts_per_step", "2", "--log_completions_steps", "1",
                   "--max_completion_length", "4", "--max_turns", "3", "--max_transcript_length", "24", "--num_eval_prompts", "2",
                   "--seed", "0")  # the old default: under TRL's 42 no episode of these two steps got an observation
    assert done.returncode == 0, done.stderr[-3000:]
    rows = read_jsonl(out / "completions.jsonl")
    assert any(t.get("tool") for r in rows for t in r["turns"])  # some episode got an observation, marked a tool's
    rows = [r for r in rows if r["step"] == 2]  # the page opens at the latest step
    page = render(load_runs([out]))
    path = tmp_path / "report.html"
    path.write_text(page)
    from selenium.webdriver.common.by import By

    browser.get(path.as_uri())
    cells = browser.find_elements(By.CSS_SELECTOR, "#completions-table td.transcript")
    assert len(cells) == len(rows)
    for cell, row in zip(cells, rows):
        turns = cell.find_elements(By.CSS_SELECTOR, "div.turn")
        expected = [("turn-tool" if t.get("tool") else f"turn-{t['role']}", t["text"].strip()) for t in row["turns"]]
        assert [(d.get_attribute("class").split()[1], d.text) for d in turns] == expected
    assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []
