"""Code-execution reward: run each completion, in a sandboxed process of its own, against the row's test cases.

A row's ``tests`` column is a list of ``[expression, expected]`` pairs of strings, e.g. ``[["f(3)", "7"], ["f(0)", "1"]]``.
The completion (put into the row's ``code_template`` where the data has that column, at ``{completion}``) is executed,
then each expression is evaluated in its namespace; a test passes where the value's ``repr`` is ``expected`` or the two
read as the same Python literal (``7`` and ``7.0``). The reward is the fraction of tests passed; a program that runs past
its time, is killed or crashes scores 0 on every test, and a row without tests abstains (None). The expected values never
enter the sandbox: the child sends back the values' reprs and the comparison is made here, so a completion cannot pass by
rewriting the checker that runs beside it.

Each completion runs in a new process, never the trainer's (``python -I -S -B`` on :mod:`reward_fns.sandbox_runner`, not a
fork of the trainer), with:

- a fresh temporary working directory (also its HOME and TMPDIR), removed afterwards, and an environment of PATH, HOME,
  TMPDIR and LANG alone;
- rlimits: CPU seconds (the wall time, rounded up), address space ``memory_mb``, ``max_output_bytes`` per written file,
  4 processes, 64 open files, no core file;
- Landlock, seccomp and, where ``unshare`` can make them here, new user, network and PID namespaces (see
  :mod:`reward_fns.sandbox_runner` and docs/failures.md for what each layer stops and what runs without it);
- a wall-time limit, after which its whole process group is killed (and, with the PID namespace, every process in it);
- its stdout and stderr in a file of the trainer's, under the file-size rlimit, read back up to ``max_output_bytes``.

Completions run in parallel on ``workers`` threads, each waiting on its own process. Identical programs with identical
tests in one call are run once.
"""

from __future__ import annotations

import ast
import functools
import marshal
import math
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from reward_fns.conversation import Completion, completion_text
from reward_fns.registry import RewardFunc, register

RUNNER = Path(__file__).with_name("sandbox_runner.py")
NAMESPACES = ("--user", "--net", "--pid", "--fork", "--kill-child")
"""``unshare``'s flags: a user namespace (no capability over the machine, even for root), no network, its own PIDs."""
LAYERS = ("namespaces", "landlock", "seccomp")
VALUE_CHARS = 1000
"""A value's repr is cut here in the child; an expected value longer than this never matches."""
_warned: set[str] = set()


@dataclass(frozen=True)
class Limits:
    """What one completion may use."""

    timeout: float = 5.0
    """Wall seconds from the process's start to its kill (its CPU rlimit is this, rounded up)."""
    memory_mb: int = 256
    """Address space (RLIMIT_AS), in MiB."""
    max_output_bytes: int = 65536
    """The largest file it may write (RLIMIT_FSIZE), its captured output and result included, and what is read back of its output."""
    processes: int = 4
    """RLIMIT_NPROC, counted in its user namespace (2 are the runner and ``unshare``); root is exempt, so seccomp refuses forks too."""
    open_files: int = 64
    """RLIMIT_NOFILE."""

    def rlimits(self) -> dict[str, int]:
        return {"cpu_seconds": max(1, math.ceil(self.timeout)), "memory_bytes": self.memory_mb << 20, "file_bytes": self.max_output_bytes,
                "processes": self.processes, "open_files": self.open_files, "value_chars": VALUE_CHARS}


@dataclass(frozen=True)
class Checked:
    """One program's run: how many tests passed, how it ended and what it printed."""

    passed: int
    total: int
    status: str
    """``ok`` (it ran to the end of its tests), ``timeout`` (killed at the wall-time limit) or ``crashed`` (it died or gave no result)."""
    elapsed: float
    """Seconds from its start to its end, the kill and the clean-up of its directory included."""
    output: str
    """Its stdout and stderr, at most ``max_output_bytes`` of them."""
    layers: tuple[str, ...] = ()
    """The sandbox layers it ran under (``namespaces``, ``landlock-<abi>``, ``seccomp``); empty when it gave no result."""

    @property
    def reward(self) -> float:
        return self.passed / self.total if self.total else 0.0


def same_value(got: str | None, expected: str) -> bool:
    """Whether a value's repr matches the expected one: equal text, or equal Python literals.

    >>> same_value("7", "7"), same_value("7.0", "7"), same_value("[1, 2]", "[1,2]"), same_value("'7'", "7"), same_value(None, "7")
    (True, True, True, False, False)
    """
    if got is None:
        return False
    if got == expected:
        return True
    try:
        return bool(ast.literal_eval(got) == ast.literal_eval(expected))
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return False


@functools.lru_cache(maxsize=1)
def namespace_prefix() -> tuple[str, ...]:
    """``unshare`` and :data:`NAMESPACES` where they start this interpreter here, else nothing (no namespaces)."""
    unshare = shutil.which("unshare")
    if unshare is None or sys.platform != "linux":
        return ()
    prefix = (unshare, *NAMESPACES)
    try:
        ok = subprocess.run([*prefix, sys.executable, "-I", "-S", "-c", "pass"], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    return prefix if ok else ()


def _wait(proc: subprocess.Popen, timeout: float) -> bool:
    """Wait up to ``timeout`` s for ``proc`` to end, without reaping it (so its process group cannot be reused before it is
    killed); True if it ended."""
    try:
        fd = os.pidfd_open(proc.pid)
    except (AttributeError, OSError):  # before Linux 5.3: poll
        deadline = time.monotonic() + timeout
        while os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True
    try:
        return bool(select.select([fd], [], [], timeout)[0])
    finally:
        os.close(fd)


def _remove_tree(path: str) -> None:
    """Remove the working directory, also where the program took its permissions away (all its processes are dead by now)."""
    shutil.rmtree(path, ignore_errors=True)
    if not os.path.lexists(path):
        return
    try:
        os.chmod(path, 0o700)
        for root, dirs, _ in os.walk(path):  # top-down: each folder is opened up before the walk goes into it
            for d in dirs:
                if not os.path.islink(os.path.join(root, d)):  # chmod follows a link, and it may point outside
                    os.chmod(os.path.join(root, d), 0o700)
    except OSError:
        pass
    shutil.rmtree(path, ignore_errors=True)


def _result(raw: bytes, n_tests: int) -> tuple[list[str | None], tuple[str, ...]] | None:
    """The child's values and layers (:func:`reward_fns.sandbox_runner.encode`), or None where what it wrote is not the
    layers' line and one value per test, exactly.

    >>> _result(b"seccomp\\n+1\\n7-\\n", 2), _result(b"seccomp\\n+9\\n7", 1), _result(b"\\n-\\n-\\n", 1)
    ((['7', None], ('seccomp',)), None, None)
    """
    head, newline, rest = raw.partition(b"\n")
    if not newline:
        return None
    values: list[str | None] = []
    at = 0
    for _ in range(n_tests):
        end = rest.find(b"\n", at)
        tag = rest[at:end] if end >= 0 else b""
        if tag == b"-":
            values.append(None)
            at = end + 1
        elif tag[:1] == b"+" and tag[1:].isdigit() and end + 1 + int(tag[1:]) <= len(rest):
            at = end + 1 + int(tag[1:])
            values.append(rest[end + 1:at].decode(errors="replace"))
        else:
            return None
    if at != len(rest):
        return None
    return values, tuple(head.decode(errors="replace").split(",")) if head else ()


def run_program(program: str, tests: Sequence[Sequence[str]], limits: Limits = Limits()) -> Checked:
    """Run ``program`` and its ``[expression, expected]`` tests in a sandboxed process of its own, and judge the values here."""
    start = time.monotonic()
    prefix = namespace_prefix()
    workdir = tempfile.mkdtemp(prefix="grpo-sandbox-")
    job = marshal.dumps({"program": program, "tests": [str(t[0]) for t in tests], "limits": limits.rlimits()})
    env = {"PATH": "/usr/bin:/bin", "HOME": workdir, "TMPDIR": workdir, "LANG": "C.UTF-8"}
    with tempfile.TemporaryFile() as stdin, tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as result:
        stdin.write(job)
        stdin.seek(0)
        try:
            proc = subprocess.Popen([*prefix, sys.executable, "-I", "-S", "-B", str(RUNNER), str(result.fileno())], stdin=stdin, stdout=out,
                                    stderr=subprocess.STDOUT, cwd=workdir, env=env, pass_fds=(result.fileno(),), start_new_session=True)
            ended = _wait(proc, limits.timeout)
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # whatever it left running in its group, or all of it at the limit
            except (ProcessLookupError, PermissionError):
                pass
            proc.wait()
        finally:
            _remove_tree(workdir)
        out.seek(0)
        output = out.read(limits.max_output_bytes).decode(errors="replace")
        result.seek(0)
        parsed = _result(result.read(limits.max_output_bytes), len(tests)) if ended else None
    elapsed = time.monotonic() - start
    if parsed is None:
        return Checked(0, len(tests), "crashed" if ended else "timeout", elapsed, output)
    values, layers = parsed
    passed = sum(same_value(v, str(t[1])) for v, t in zip(values, tests))
    return Checked(passed, len(tests), "ok", elapsed, output, (("namespaces",) if prefix else ()) + layers)


def run_programs(programs: Sequence[str], tests: Sequence[Sequence[Sequence[str]]], limits: Limits = Limits(),
                 workers: int | None = None) -> list[Checked]:
    """:func:`run_program` for each program with its tests, on ``workers`` threads (default: one per CPU); identical
    (program, tests) pairs run once."""
    keys = [(p, tuple((str(e), str(x)) for e, x in t)) for p, t in zip(programs, tests)]
    unique = list(dict.fromkeys(keys))
    if len(unique) == 1:
        done = [run_program(unique[0][0], unique[0][1], limits)]
    else:
        with ThreadPoolExecutor(max_workers=min(workers or os.cpu_count() or 1, len(unique) or 1)) as pool:
            done = list(pool.map(lambda k: run_program(k[0], k[1], limits), unique))
    by_key = dict(zip(unique, done))
    _warn_missing_layers(done)
    return [by_key[k] for k in keys]


def _warn_missing_layers(done: Sequence[Checked]) -> None:
    """Say once per process which sandbox layers this machine does not give (the program ran without them)."""
    for checked in done:
        if checked.status != "ok":
            continue
        missing = [name for name in LAYERS if not any(layer.startswith(name) for layer in checked.layers)]
        new = [name for name in missing if name not in _warned]
        if new:
            _warned.update(new)
            warnings.warn(f"code_tests: this machine gives the sandbox no {', '.join(new)}; see docs/failures.md for what runs uncontained",
                          RuntimeWarning, stacklevel=3)
        return


@register("code_tests", factory=True)
def code_tests(*, timeout: float = 5.0, memory_mb: int = 256, max_output_bytes: int = 65536, workers: int | None = None) -> RewardFunc:
    """The fraction of the row's ``tests`` that the completion passes, run in a sandbox per completion (0 on a timeout or
    crash; None, abstaining, for a row without tests or data without the column). ``timeout`` is wall seconds per
    completion, ``workers`` how many run at once (default: one per CPU).

    >>> reward = code_tests(timeout=0.5)
    >>> tests = [["f(1)", "2"], ["f(2)", "4"]]
    >>> reward(completions=["def f(x):\\n    return 2 * x", "def f(x): return x + 1", "while True: pass"], tests=[tests] * 3)
    [1.0, 0.5, 0.0]
    >>> reward(completions=["x * x"], tests=[[["f(3)", "9"]]], code_template=["def f(x):\\n    return {completion}\\n"])
    [1.0]
    """
    limits = Limits(timeout=timeout, memory_mb=memory_mb, max_output_bytes=max_output_bytes)

    def code_tests_reward(completions: list[Completion], tests: list[Any] | None = None, code_template: list[str] | None = None,
                          **kwargs: Any) -> list[float | None]:
        templates = code_template or ["{completion}"] * len(completions)
        programs = [str(t).replace("{completion}", completion_text(c)) for c, t in zip(completions, templates)]
        rows = [list(t or []) for t in (tests or [None] * len(completions))]
        tested = [i for i, row in enumerate(rows) if row]
        checked = dict(zip(tested, run_programs([programs[i] for i in tested], [rows[i] for i in tested], limits, workers)))
        return [checked[i].reward if i in checked else None for i in range(len(rows))]

    return code_tests_reward
