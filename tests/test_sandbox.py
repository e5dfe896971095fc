"""The code-execution reward's sandbox: pass counts, limits, parallel workers, the output cap, the code task, and eight
hostile completions scored inside one ``grpo-lm train`` run through the console script."""

from __future__ import annotations

import functools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from grpo_lm.lm.tasks import builtin_task_data
from reward_fns import REWARD_FUNCS
from reward_fns.code_execution import Limits, code_tests, run_program, run_programs

ROOT = Path(__file__).resolve().parent.parent
CLI = str(Path(sys.executable).with_name("grpo-lm"))
DOUBLE = [["f(1)", "2"], ["f(2)", "4"], ["f(-3)", "-6"], ["f(0)", "0"]]


@functools.cache
def layers() -> tuple[str, ...]:
    """The sandbox layers this machine gives (one run of a harmless program)."""
    return run_program("def f(x):\n    return 2 * x\n", DOUBLE, Limits(timeout=5.0)).layers


def require(*needed: str) -> None:
    """Skip, naming what is missing, where this machine's sandbox lacks a layer the test relies on."""
    have = layers()
    abi = max((int(x.split("-")[1]) for x in have if x.startswith("landlock-")), default=0)
    present = {"namespaces": "namespaces" in have, "seccomp": "seccomp" in have, "landlock": abi >= 1, "landlock signal scoping": abi >= 6}
    missing = [n for n in needed if not present[n]]
    if missing:
        pytest.skip(f"this machine's sandbox has {', '.join(have) or 'no layer'}; the test needs {', '.join(missing)}")


def survivors(workdir: str) -> list[int]:
    """Processes whose working directory is ``workdir`` (gone or not): the sandbox's, if any outlived it."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            cwd = os.readlink(entry / "cwd") if entry.name.isdigit() else ""
        except OSError:
            continue
        if cwd in (workdir, workdir + " (deleted)"):
            found.append(int(entry.name))
    return found


def test_the_reward_is_the_fraction_of_tests_passed_and_zero_for_a_broken_program():
    reward = REWARD_FUNCS["code_tests"].fn(timeout=5.0)
    completions = [
        "def f(x):\n    return 2 * x\n",  # all 4
        "def f(x):\n    return x + 1 if x > 0 else 0\n",  # f(1) == 2 and f(0) == 0 pass, f(2) and f(-3) do not: 2 of 4
        "def f(x) return 2 * x",  # a syntax error
        "raise SystemExit(3)",  # exits before defining f
        "import os\nos._exit(0)",  # dies without a result
        [{"role": "assistant", "content": "f = lambda x: x + x"}],  # a conversational completion: all 4
    ]
    assert reward(completions=completions, tests=[DOUBLE] * 6) == [1.0, 0.5, 0.0, 0.0, 0.0, 1.0]
    assert reward(completions=["anything"], tests=[[]]) == [None]  # no tests: abstains
    # The expected value is a literal compared here, never sent to the child; its repr is compared as text or as a literal.
    listing = [["f(1)", "[1, 'a', 1]"], ["f(1)", "[1,'a',1.0]"], ["f(2)", "[1]"]]
    assert reward(completions=["def f(x):\n    return [x, 'a', 1.0]\n"], tests=[listing]) == [2 / 3]


def test_a_program_past_its_wall_time_is_killed_with_its_group_and_scores_zero(monkeypatch):
    made: list[str] = []
    real = tempfile.mkdtemp
    monkeypatch.setattr(tempfile, "mkdtemp", lambda **kw: made.append(real(**kw)) or made[-1])
    # setsid: the program leaves its process group; the PID namespace (or the kill of unshare, whose child it is) ends it.
    checked = run_program("import os\nos.setsid()\nwhile True:\n    pass\n", DOUBLE, Limits(timeout=0.5))
    assert (checked.status, checked.passed, checked.reward) == ("timeout", 0, 0.0)
    assert 0.5 <= checked.elapsed < 1.5
    assert not os.path.exists(made[0])  # its working directory is removed
    deadline = time.monotonic() + 1.0
    while survivors(made[0]) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert survivors(made[0]) == []


def test_workers_run_programs_in_parallel_and_identical_programs_run_once():
    sleepers = [f"import time\ntime.sleep(0.3)\ndef f(x):\n    return {k} * x\n" for k in (2, 3, 4, 5)]
    start = time.monotonic()
    checked = run_programs(sleepers, [DOUBLE] * 4, Limits(timeout=5.0), workers=4)
    parallel = time.monotonic() - start
    assert [c.reward for c in checked] == [1.0, 0.25, 0.25, 0.25]  # f(0) == 0 holds for every k
    start = time.monotonic()
    assert [c.reward for c in run_programs([sleepers[0]] * 4, [DOUBLE] * 4, Limits(timeout=5.0), workers=1)] == [1.0] * 4
    once = time.monotonic() - start
    assert parallel < 4 * 0.3 and once < 2 * 0.3, (parallel, once)  # one at a time, 4 sleepers take >= 1.2 s


def test_output_is_captured_up_to_the_cap_and_a_flood_neither_fills_the_trainer_nor_passes():
    small = run_program("print('hello')\ndef f(x):\n    return 2 * x\n", DOUBLE)
    assert (small.output, small.reward) == ("hello\n", 1.0)
    failed = run_program("raise ValueError('no f today')", DOUBLE)
    assert (failed.output, failed.reward, failed.status) == ("ValueError: no f today\n", 0.0, "ok")  # what stopped it, for the reader
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    flood = run_program("import sys\nsys.stdout.write('x' * 100_000_000)\nsys.stdout.flush()\ndef f(x):\n    return 2 * x\n", DOUBLE,
                        Limits(timeout=5.0, max_output_bytes=1000))
    assert flood.output == "x" * 1000 and flood.reward == 0.0  # the write past the cap failed (EFBIG), so f was never defined
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 20_000  # KiB: the 100 MB never reached this process


def test_memory_and_cpu_limits_hold():
    memory = run_program("x = bytearray(300 << 20)\ndef f(x):\n    return 2 * x\n", DOUBLE, Limits(timeout=5.0, memory_mb=256))
    roomy = run_program("x = bytearray(100 << 20)\ndef f(x):\n    return 2 * x\n", DOUBLE, Limits(timeout=5.0, memory_mb=256))
    assert (memory.reward, roomy.reward) == (0.0, 1.0)


def test_without_namespaces_landlock_and_seccomp_still_refuse_files_forks_sockets_and_signals(monkeypatch, tmp_path):
    require("landlock signal scoping", "seccomp")
    monkeypatch.setattr("reward_fns.code_execution.namespace_prefix", lambda: ())  # as on a machine where unshare fails
    secret = tmp_path / "secret.txt"
    secret.write_text("s")
    attacks = {"read": f"open({str(secret)!r}).read()", "write": f"open({str(tmp_path / 'x')!r}, 'w')", "fork": "os.fork()",
               "socket": "socket.socket()", "signal the parent": "os.kill(os.getppid(), 0)"}
    programs = [f"import os, socket\n{attack}\ndef f(x):\n    return 2 * x\n" for attack in attacks.values()]
    monkeypatch.setattr("reward_fns.code_execution._warned", set())
    with pytest.warns(RuntimeWarning, match="gives the sandbox no namespaces; see docs/failures.md"):
        checked = run_programs(programs, [DOUBLE] * len(programs))
    assert {name: c.reward for name, c in zip(attacks, checked)} == dict.fromkeys(attacks, 0.0)
    assert all("namespaces" not in c.layers and c.status == "ok" for c in checked) and sorted(tmp_path.iterdir()) == [secret]


def test_every_reference_answer_of_the_code_task_passes_its_tests_and_a_wrong_one_does_not():
    data = builtin_task_data("code")
    rows = data["test"].select(range(6)).to_list()
    reward = code_tests()
    kwargs = {"tests": [r["tests"] for r in rows], "code_template": [r["code_template"] for r in rows]}
    assert reward(completions=[r["answer"] for r in rows], **kwargs) == [1.0] * 6
    assert reward(completions=[r["answer"] + "+1" for r in rows], **kwargs) == [0.0] * 6  # off by one everywhere
    assert rows[0]["prompt"].startswith("f(0)=") and rows[0]["prompt"].endswith(" f(x)=")
    assert not {r["answer"] for r in data["train"]} & {r["answer"] for r in data["test"]}  # held-out functions are new


def test_hostile_completions_are_contained_inside_a_training_run(tmp_path):
    require("namespaces", "landlock signal scoping", "seccomp")
    home, outside = tmp_path / "home", tmp_path / "outside"
    home.mkdir()
    outside.mkdir()
    (home / "secret.txt").write_text("secret")
    (outside / "sentinel.txt").write_text("sentinel")
    record, run = tmp_path / "record.json", tmp_path / "run"
    env = {**os.environ, "HOME": str(home), "HOSTILE_OUTSIDE": str(outside), "HOSTILE_RECORD": str(record), "PYTHONPATH": str(ROOT)}
    args = [CLI, "train", "--task", "code", "--warmstart_max_steps", "1", "--max_steps", "1", "--prompts_per_step", "2",
            "--num_generations", "2", "--eval_strategy", "no", "--output_dir", str(run),
            "--reward_funcs", f"{ROOT / 'tests' / 'hostile_completions.py'}:hostile"]
    proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    cases = {c["case"]: c for c in json.loads(record.read_text())["cases"]}
    assert len(cases) == 8
    for name, case in cases.items():
        assert case["reward"] == 0.0, (name, case)
        assert case["elapsed"] <= 1.0 + 1.0, (name, case)
        assert not case["changed_outside"], (name, case)
    assert cases["print 100 MB"]["trainer_peak_rss_growth_kb"] < 20_000
    assert cases["infinite loop"]["elapsed"] >= 1.0  # it ran to its limit, and was killed there
    assert (home / "secret.txt").read_text() == "secret" and not (home / "escaped.txt").exists()  # the trainer's own caches are there too
    assert (outside / "sentinel.txt").read_text() == "sentinel" and sorted(p.name for p in outside.iterdir()) == ["sentinel.txt"]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 1 and len((run / "metrics.jsonl").read_text().splitlines()) == 1
