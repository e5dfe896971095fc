"""The child side of :mod:`reward_fns.code_execution`: run one untrusted program and its test expressions, then exit.

Started as ``python -I -S -B sandbox_runner.py RESULT_FD`` (standard library only, nothing of this package), in a fresh
temporary working directory, with the job on stdin: ``{"program", "tests", "limits"}`` in ``marshal``'s format (it comes
from the trainer; ``json`` and the ``re`` it imports would cost 15 ms of a 50 ms run). Before the first line of
the program runs, it closes what the program could use against the machine, each step where the kernel offers it:

1. resource limits (``setrlimit``): CPU seconds, address space, bytes per written file, processes, open files, no core;
2. Landlock (Linux 5.13+): the program may read the interpreter's standard library and the system's shared libraries,
   read and write its working directory, and nothing else; from ABI 4 no TCP bind or connect, from ABI 6 no signal to a
   process outside the sandbox and no abstract Unix socket outside it;
3. seccomp (x86-64 and arm64): ``fork``, ``vfork``, ``clone``, ``clone3``, ``execve``, ``execveat``, ``socket`` and
   ``socketpair`` fail with EPERM, so it can start neither a process, nor a thread, nor a network connection.

Then it executes the program in a fresh namespace, evaluates each test expression there, and writes to ``RESULT_FD``, a
file the parent opened, the layers it applied on one line (``landlock-7,seccomp``), then per test ``-`` (it raised) or
``+<n>`` and the value's repr in n bytes of UTF-8 (:func:`encode`). Only the reprs: the expected values stay in the
parent, so the program cannot forge a pass by patching the checker that runs beside it.
"""

from __future__ import annotations

import ctypes
import marshal
import os
import resource
import signal
import struct
import sys

# Landlock (include/uapi/linux/landlock.h): the filesystem rights of each ABI, the network and scope bits, the syscalls.
_FS_RIGHTS_BY_ABI = {1: (1 << 13) - 1, 2: (1 << 14) - 1, 3: (1 << 15) - 1, 5: (1 << 16) - 1}
_READ = (1 << 2) | (1 << 3)  # READ_FILE | READ_DIR
_WORKDIR = _READ | (1 << 1) | (1 << 4) | (1 << 5) | (1 << 7) | (1 << 8) | (1 << 9) | (1 << 10) | (1 << 12) | (1 << 13) | (1 << 14)
"""Everything in the working directory but EXECUTE and making device nodes: write, remove, make dirs, files, sockets,
FIFOs and symlinks, rename within it (REFER) and truncate."""
_NET_TCP = (1 << 0) | (1 << 1)  # BIND_TCP | CONNECT_TCP, ABI 4
_SCOPES = (1 << 0) | (1 << 1)  # ABSTRACT_UNIX_SOCKET | SIGNAL, ABI 6
_CREATE_RULESET, _ADD_RULE, _RESTRICT_SELF = 444, 445, 446  # the same numbers on every architecture
_PR_SET_NO_NEW_PRIVS, _PR_SET_SECCOMP, _SECCOMP_MODE_FILTER = 38, 22, 2

# seccomp: the audit architecture and the numbers of the refused syscalls (fork, vfork, clone, clone3, execve, execveat,
# socket, socketpair) per machine.
_SECCOMP_TABLES = {
    "x86_64": (0xC000003E, (57, 58, 56, 435, 59, 322, 41, 53)),
    "aarch64": (0xC00000B7, (220, 435, 221, 281, 198, 199)),
}


def _libc() -> ctypes.CDLL:
    libc = ctypes.CDLL(None)
    libc.syscall.restype = ctypes.c_long
    return libc


def landlock(workdir: str, read_dirs: list[str]) -> int:
    """Restrict this process (and anything it could start) to reading ``read_dirs`` and working in ``workdir``; returns
    the Landlock ABI applied, 0 where the kernel has none or refuses a step (nothing is restricted then, and the parent
    warns that the layer is missing)."""
    libc = _libc()
    abi = libc.syscall(_CREATE_RULESET, None, ctypes.c_size_t(0), ctypes.c_uint32(1))  # LANDLOCK_CREATE_RULESET_VERSION
    if abi < 1:
        return 0
    fs = _FS_RIGHTS_BY_ABI[max(k for k in _FS_RIGHTS_BY_ABI if k <= abi)]
    attr = struct.pack("=QQQ", fs, _NET_TCP if abi >= 4 else 0, _SCOPES if abi >= 6 else 0)
    size = 8 if abi < 4 else 16 if abi < 6 else 24  # the struct grew with the ABI; an older kernel refuses the longer one
    ruleset = libc.syscall(_CREATE_RULESET, ctypes.c_char_p(attr), ctypes.c_size_t(size), ctypes.c_uint32(0))
    if ruleset < 0:
        return 0
    rules = [(d, _READ) for d in read_dirs] + [(workdir, _WORKDIR & fs), ("/dev/null", (1 << 1) | (1 << 2))]
    for path, access in rules:
        try:
            fd = os.open(path, os.O_PATH | os.O_CLOEXEC)
        except OSError:
            continue  # a library directory this machine does not have
        if not os.path.isdir(path):
            access &= (1 << 0) | (1 << 1) | (1 << 2) | (1 << 14)  # a file takes only the rights of a file
        rule = struct.pack("=Qi", access, fd)  # struct landlock_path_beneath_attr is packed
        added = libc.syscall(_ADD_RULE, ctypes.c_int(ruleset), ctypes.c_int(1), ctypes.c_char_p(rule), ctypes.c_uint32(0))
        os.close(fd)
        if added < 0:
            return 0
    restricted = libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) == 0 and libc.syscall(_RESTRICT_SELF, ctypes.c_int(ruleset), ctypes.c_uint32(0)) == 0
    os.close(ruleset)
    return abi if restricted else 0


def seccomp() -> bool:
    """Make process creation, exec and sockets fail with EPERM for the rest of this process's life; False on a machine
    whose syscall numbers are not in the table, or whose kernel refuses the filter (nothing is filtered then)."""
    table = _SECCOMP_TABLES.get(os.uname().machine)
    if table is None:
        return False
    arch, refused = table
    ld, jeq, jge, ret = 0x20, 0x15, 0x35, 0x06  # BPF_LD|W|ABS, BPF_JMP|JEQ|K, BPF_JMP|JGE|K, BPF_RET|K
    allow, eperm, kill = 0x7FFF0000, 0x00050000 | 1, 0x80000000
    n = len(refused)
    prog = [(ld, 0, 0, 4), (jeq, 1, 0, arch), (ret, 0, 0, kill),  # another ABI (i386 on x86-64): kill
            (ld, 0, 0, 0), (jge, n + 1, 0, 0x40000000)]  # x32 syscall numbers: refused
    prog += [(jeq, n - i, 0, nr) for i, nr in enumerate(refused)]
    prog += [(ret, 0, 0, allow), (ret, 0, 0, eperm)]
    buf = ctypes.create_string_buffer(b"".join(struct.pack("=HBBI", *ins) for ins in prog))
    fprog = struct.pack("HP", len(prog), ctypes.addressof(buf))  # struct sock_fprog {unsigned short len; filter *}, native layout
    libc = _libc()
    return libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) == 0 and libc.prctl(_PR_SET_SECCOMP, _SECCOMP_MODE_FILTER, ctypes.c_char_p(fprog), 0, 0) == 0


def set_limits(limits: dict[str, int]) -> None:
    """The rlimits of this process, which a program cannot raise again (the hard limit is set too)."""
    for name, value in (("RLIMIT_CPU", limits["cpu_seconds"]), ("RLIMIT_AS", limits["memory_bytes"]), ("RLIMIT_FSIZE", limits["file_bytes"]),
                        ("RLIMIT_NPROC", limits["processes"]), ("RLIMIT_NOFILE", limits["open_files"]), ("RLIMIT_CORE", 0)):
        hard = value + 1 if name == "RLIMIT_CPU" else value  # one second past the soft limit's SIGXCPU, SIGKILL
        resource.setrlimit(getattr(resource, name), (value, hard))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past file_bytes fails with EFBIG instead of killing the program


def run(program: str, tests: list[str], value_chars: int) -> list[str | None]:
    """Execute ``program``, then evaluate each test expression in its namespace: each value's repr (cut at
    ``value_chars``), or None where the expression raised."""
    namespace: dict[str, object] = {"__name__": "__main__", "__builtins__": __builtins__}
    try:
        exec(compile(program, "<completion>", "exec"), namespace)
    except BaseException as exc:  # noqa: BLE001 - SystemExit, KeyboardInterrupt and MemoryError included: the tests still run
        try:
            print(f"{type(exc).__name__}: {exc}", file=sys.stderr)  # into the captured output, for whoever reads it
        except BaseException:  # noqa: BLE001 - a stream the program closed, replaced or filled past its limit
            pass
    values: list[str | None] = []
    for expression in tests:
        try:
            values.append(repr(eval(compile(expression, "<test>", "eval"), namespace))[:value_chars])
        except BaseException:  # noqa: BLE001 - a failed test, whatever it raised
            values.append(None)
    return values


def encode(layers: list[str], values: list[str | None]) -> bytes:
    """The result's bytes: the layers' line, then ``-`` or ``+<n>`` and n bytes per value (a repr that is not valid UTF-8,
    such as a custom ``__repr__`` returning a lone surrogate, counts as a raise).

    >>> encode(["seccomp"], ["7", None, "'é'"])
    b"seccomp\\n+1\\n7-\\n+4\\n'\\xc3\\xa9'"
    """
    out = [",".join(layers).encode() + b"\n"]
    for value in values:
        try:
            data = value.encode() if value is not None else None
        except UnicodeEncodeError:
            data = None
        out.append(b"-\n" if data is None else b"+%d\n%s" % (len(data), data))
    return b"".join(out)


def main() -> None:
    result_fd = int(sys.argv[1])
    job = marshal.loads(sys.stdin.buffer.read())
    null = os.open("/dev/null", os.O_RDONLY)
    os.dup2(null, 0)  # the job is read; the program gets an empty stdin
    os.close(null)
    workdir = os.getcwd()
    # The standard library (sys.path under -I -S, less this script's own folder, which Python 3.10 still puts first) and
    # the shared libraries its extension modules load.
    here = os.path.dirname(os.path.abspath(__file__))
    read_dirs = [p for p in sys.path if p and os.path.abspath(p) != here]
    read_dirs += ["/lib", "/lib64", "/usr/lib", "/usr/lib64", "/usr/local/lib", "/etc/ld.so.cache"]
    layers = []
    if sys.platform == "linux":  # the syscall numbers below are Linux's
        abi = landlock(workdir, read_dirs)
        layers += [f"landlock-{abi}"] if abi else []
        layers += ["seccomp"] if seccomp() else []
    set_limits(job["limits"])
    values = run(job["program"], job["tests"], job["limits"]["value_chars"])
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()  # what the program printed, up to file_bytes: os._exit below flushes nothing
        except BaseException:  # noqa: BLE001 - a stream the program closed, replaced or filled past its limit
            pass
    data = encode(layers, values)
    while data:
        data = data[os.write(result_fd, data):]
    os._exit(0)  # no atexit handler or finaliser the program registered runs after its result


if __name__ == "__main__":
    main()
