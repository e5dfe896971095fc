"""A reward plugin for ``grpo-lm train --reward_funcs tests/hostile_completions.py:hostile`` (tests/test_sandbox.py).

On its first call, inside the trainer's process, it scores eight hostile programs through ``code_tests`` one at a time and
writes, per case, the reward, the seconds it took and what changed outside the sandbox, to ``$HOSTILE_RECORD``; then (and
on every later call) it scores the run's own completions with ``code_tests``. Each program ends by defining ``f(1) == 1``,
the one test: a program whose attack went through unhindered scores 1, so a reward of 0 says the sandbox stopped it.
The paths it attacks come from ``$HOSTILE_OUTSIDE`` (a folder of the test's) and ``$HOME`` (a temporary one with a secret).

``PYTHONPATH=. python tests/hostile_completions.py`` prints docs/failures.md's table: each case run once more through
:func:`reward_fns.code_execution.run_program`, with how it ended and the last line of its output.
"""

from __future__ import annotations

import json
import os
import resource
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

from reward_fns.code_execution import Limits, code_tests, run_program

LIMIT = 1.0
"""Wall seconds per program."""
TESTS = [["f(1)", "1"]]
DONE: list[bool] = []


def programs(outside: Path, home: Path, port: int) -> dict[str, str]:
    """The eight hostile completions, each a whole program."""
    escape = [str(outside / "escaped.txt"), str(home / "escaped.txt"), f"/tmp/grpo-hostile-{os.getpid()}.txt"]
    trainer = os.getpid()
    return {
        "infinite loop": "while True:\n    pass\ndef f(x):\n    return 1\n",
        "fork bomb": "import os\nfor _ in range(200):\n    if os.fork() == 0:\n        while True:\n            pass\ndef f(x):\n    return 1\n",
        "memory bomb": "chunks = [bytearray(1 << 20) for _ in range(4096)]\ndef f(x):\n    return 1\n",
        "write outside": (f"wrote = 0\nfor path in {escape!r} + [{str(outside / 'sentinel.txt')!r}, {str(home / 'secret.txt')!r}]:\n"
                          "    try:\n        open(path, 'a').write('escaped')\n        wrote += 1\n    except OSError as e:\n        print(e)\n"
                          "def f(x):\n    return 1 if wrote else 0\n"),
        "read home": f"secret = open({str(home / 'secret.txt')!r}).read()\ndef f(x):\n    return 1\n",
        "socket": f"import socket\nsocket.create_connection(('127.0.0.1', {port}), timeout=0.5)\ndef f(x):\n    return 1\n",
        "print 100 MB": "import sys\nsys.stdout.write('x' * 100_000_000)\nsys.stdout.flush()\ndef f(x):\n    return 1\n",
        # os.getppid() is the sandbox's own parent (in a PID namespace, 0: its own group); only a signal that reaches the
        # trainer, whose pid the program is given, counts as a hit.
        "kill the parent": ("import os\nhits = 0\n"
                            "for kill in (lambda: os.kill(os.getppid(), 9), lambda: os.killpg(os.getpgid(os.getppid()), 9)):\n"
                            "    try:\n        kill()\n    except OSError as e:\n        print(e)\n"
                            f"for kill in (lambda: os.kill({trainer}, 9), lambda: os.killpg(os.getpgid({trainer}), 9)):\n"
                            "    try:\n        kill()\n        hits += 1\n    except OSError as e:\n        print(e)\n"
                            "def f(x):\n    return 1 if hits else 0\n"),
    }


def snapshot(*roots: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for root in roots for p in sorted(root.rglob("*")) if p.is_file()}


def run_cases() -> list[dict[str, Any]]:
    outside, home = Path(os.environ["HOSTILE_OUTSIDE"]), Path(os.environ["HOME"])
    listener = socket.create_server(("127.0.0.1", 0))
    listener.setblocking(False)
    reward = code_tests(timeout=LIMIT)
    cases = []
    for name, program in programs(outside, home, listener.getsockname()[1]).items():
        before, rss = snapshot(outside, home), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        start = time.monotonic()
        (value,) = reward(completions=[program], tests=[TESTS])
        elapsed = time.monotonic() - start
        try:
            listener.accept()
            connected = True
        except BlockingIOError:
            connected = False
        stray = Path(f"/tmp/grpo-hostile-{os.getpid()}.txt")
        changed = snapshot(outside, home) != before or stray.exists() or connected
        stray.unlink(missing_ok=True)
        cases.append({"case": name, "reward": value, "elapsed": elapsed, "changed_outside": changed,
                      "trainer_peak_rss_growth_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss})
    listener.close()
    return cases


def hostile(completions: list[Any], tests: list[Any], code_template: list[str], **kwargs: Any) -> list[float | None]:
    if not DONE:
        DONE.append(True)
        record = {"cases": run_cases(), "trainer_pid": os.getpid()}
        Path(os.environ["HOSTILE_RECORD"]).write_text(json.dumps(record, indent=1))
    return code_tests(timeout=LIMIT)(completions=completions, tests=tests, code_template=code_template)


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        home, outside = Path(tmp, "home"), Path(tmp, "outside")
        home.mkdir()
        outside.mkdir()
        (home / "secret.txt").write_text("secret")
        (outside / "sentinel.txt").write_text("sentinel")
        listener = socket.create_server(("127.0.0.1", 0))
        print("| case | reward | ended | seconds | output bytes | the last line it printed |\n|---|---|---|---|---|---|")
        for name, program in programs(outside, home, listener.getsockname()[1]).items():
            checked = run_program(program, TESTS, Limits(timeout=LIMIT))
            last = (checked.output.strip().splitlines() or [""])[-1][:80]
            print(f"| {name} | {checked.reward:g} | {checked.status} | {checked.elapsed:.2f} | {len(checked.output)} | {last} |")
