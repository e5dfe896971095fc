"""The GPU path checked in one run on one GPU: the default preset in float32 and bfloat16, the fast path against transformers, FSDP2.

    .venv/bin/python scripts/gpu_check.py                                   # on a machine with a CUDA GPU: benchmarks/gpu.md and gpu.json
    .venv/bin/python scripts/gpu_check.py --device cpu --out /tmp/gpu_check # the same logic on CPU, tiny budgets (a smoke test)

Never part of CI. The budgets below are sized so that the whole script fits 8 minutes on one
H100 (``time_budget_s``, 480 s); a part that would start past it is not run and reported as FAIL.
Each part runs in a child process of its own, so a crash (a CUDA error included) fails that part
only, and the report is rewritten after every part, so a run killed midway keeps what it measured.

What is run, and how:

* **Prepare.** The warm-started ``builtin:tiny`` is built (on CPU, as ``grpo-lm train`` builds it)
  or found in its cache, before anything is timed.
* **Fast path against transformers** (one child). On ``device``, for the built-in model and for
  three small randomly initialised decoders built here as tests/test_fast_decoder.py builds them
  (a Llama with grouped-query attention, llama3 rope scaling and an untied head; a Qwen2 with q/k/v
  biases; a Qwen3 with per-head q/k norms and head_dim 32 != width / heads; every bias and norm
  weight drawn at random): 16 held-out addition prompts x G = 4, 8 completion tokens. For each of
  ``seeds``, ``sample`` with ``fast=False`` (``model.generate``) and ``fast=True``
  (``fast_decoder.decode``) under the same ``torch.manual_seed``: the sampled tokens must be equal.
  Then ``token_logprobs`` of those completions through both forwards, prompts shared (G = 4) and
  not (G = 1): the largest absolute difference over real completion tokens must be <= 1e-4 in
  float32. The built-in model in bfloat16 too, where the bound is 0.25: bfloat16 keeps 8 bits of
  mantissa, so a logit near 16 is rounded to a step of 0.0625 and the two paths, which round at
  different points, differ by a few such steps (0.109 measured on CPU over these 512 tokens). There
  equal tokens are reported, as the share of rows sampled alike, but not required: two tokens
  whose probabilities lie within bfloat16 rounding of each other may swap on one path, and the
  row then goes its own way.
* **The default preset** (the built-in model, the addition task, every option at its default but
  ``max_steps``, ``num_eval_prompts``, ``eval_strategy: no`` and ``device``), launched through the
  console script as users launch it, three times: ``dtype: float32``, ``dtype: bfloat16`` (the
  weights and AdamW state in bfloat16) and ``bf16: true`` (TRL's autocast, weights in float32).
  Each reports held-out accuracy before and after (greedy, the first ``num_eval_prompts`` held-out
  prompts), completions/s (completions over the sum of the trainer's ``step_time``: generation to
  the end of the update, start-up and evaluation outside), the median step time, the largest
  ``memory/peak_mb`` (on CUDA ``torch.cuda.max_memory_allocated`` within a step; on CPU the
  process's peak resident set) and which forward ran. PASS when it exits 0, logs ``steps`` rows
  and every loss and grad norm is finite. Accuracy is a figure, not a gate.
* **FSDP2 on one GPU.** ``torchrun --standalone --nproc_per_node 1 grpo-lm train`` with
  ``--fsdp full_shard`` and the same command without it, both with ``fast_decoder: false``
  (FSDP2 switches the fast path off, so both run the model's own forward and differ in sharding
  only), ``fsdp_steps`` steps. Reported: the largest ``memory/peak_mb`` of each and their ratio
  (on one process FSDP2 shards nothing, so this measures its own overhead, not a saving), and
  completions/s. PASS when both finish, the sharded run's checkpoint holds DCP shards (and the
  other's does not), ``final/`` of the sharded run loads with
  ``AutoModelForCausalLM``, and the first step is the unsharded one: the same reward (the same
  samples) and loss and grad norm within 1e-4 relative.

Writes ``gpu.json`` and ``gpu.md`` under ``out`` (the device, torch, CUDA and NCCL versions, the
date, the commit, every figure, one PASS/FAIL line per check); runs and one log per child go under
``work_dir``. Exits 1 if any check fails, 2 on bad options.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

ROOT = Path(__file__).resolve().parent.parent
# The console scripts beside this interpreter (a venv's bin/), else on PATH (an install with pip --target puts them elsewhere).
SEARCH_PATH = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
GRPO_LM = shutil.which("grpo-lm", path=SEARCH_PATH)
TORCHRUN = shutil.which("torchrun", path=SEARCH_PATH)
TASK = "addition"
FLOAT32_LOGPROB_ATOL = 1e-4
BFLOAT16_LOGPROB_ATOL = 0.25
FSDP_FIRST_STEP_RTOL = 1e-4
BUDGETS = {  # device: the budgets taken for the fields left unset (None)
    "cuda": {"steps": 200, "fsdp_steps": 40, "num_eval_prompts": 500},
    "cpu": {"steps": 2, "fsdp_steps": 2, "num_eval_prompts": 8},
}


@dataclass
class CheckArgs:
    """Options of scripts/gpu_check.py."""

    device: Literal["cuda", "cpu"] = "cuda"
    """Where every part runs. cpu runs the same logic with tiny budgets, a smoke test of this script, whose report must go elsewhere (--out)."""
    steps: int | None = None
    """max_steps of each default-preset run (float32, dtype bfloat16, bf16 autocast); unset: 200 on cuda, 2 on cpu."""
    fsdp_steps: int | None = None
    """max_steps of each of the two FSDP2 comparison runs; unset: 40 on cuda, 2 on cpu."""
    num_eval_prompts: int | None = None
    """Held-out prompts scored before and after each default-preset run; unset: 500 (the preset's) on cuda, 8 on cpu."""
    seeds: int = 3
    """Seeds 0..N-1 under which the fast path and transformers each sample, per model."""
    time_budget_s: float = 480.0
    """A part that would start after this many seconds of the script is not run (FAIL), and each child is stopped at it."""
    out: str = "benchmarks"
    """Directory that gets gpu.json and gpu.md."""
    work_dir: str = "runs/gpu_check"
    """Run outputs and one log per child."""

    def budget(self, name: str) -> int:
        """A budget field's value, or the device's default for it."""
        value = getattr(self, name)
        return BUDGETS[self.device][name] if value is None else value


class Clock:
    """Seconds since the script started, and what is left of its budget."""

    def __init__(self, budget_s: float) -> None:
        self.start, self.budget_s = time.perf_counter(), budget_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def left(self) -> float:
        return self.budget_s - self.elapsed()


class OutOfTime(Exception):
    """A part was due to start, or was still running, when the time budget ran out."""


# ------------------------------------------------------------------------- fast path (child) ----
def random_decoders() -> dict[str, Any]:
    """The small randomly initialised decoders of tests/test_fast_decoder.py, on the built-in tokenizer: name -> builder."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM, Qwen2Config, Qwen2ForCausalLM, Qwen3Config, Qwen3ForCausalLM

    from grpo_lm.lm.tiny_model import build_tokenizer

    tok = build_tokenizer()
    base = dict(vocab_size=len(tok), hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4,
                num_key_value_heads=2, max_position_embeddings=64, pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id,
                bos_token_id=None)
    rope = {"rope_type": "llama3", "rope_theta": 500000.0, "factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0,
            "original_max_position_embeddings": 16}

    def build(config_class: type, model_class: type, **overrides: Any) -> Any:
        torch.manual_seed(2)
        model = model_class(config_class(**{**base, **overrides}))
        with torch.no_grad():  # transformers sets biases to 0 and norms to 1, which would hide one put in the wrong row
            for name, p in model.named_parameters():
                if name.endswith("bias"):
                    p.normal_(std=0.3)
                elif "norm" in name:
                    p.normal_(mean=1.0, std=0.3)
        return model.eval()

    return {
        "llama (GQA, llama3 rope, untied head)": lambda: build(LlamaConfig, LlamaForCausalLM, rope_parameters=rope, tie_word_embeddings=False),
        "qwen2 (q/k/v biases, tied head)": lambda: build(Qwen2Config, Qwen2ForCausalLM, tie_word_embeddings=True),
        "qwen3 (q/k norms, head_dim 32)": lambda: build(Qwen3Config, Qwen3ForCausalLM, head_dim=32, tie_word_embeddings=True),
    }


def compare_fast_path(model: Any, tokenizer: Any, prompts: list[str], seeds: int, group: int, completion_tokens: int) -> dict[str, Any]:
    """Sampled tokens under each seed (fast against generate) and the largest log-prob difference on those samples."""
    import torch

    from grpo_lm.lm import fast_weights
    from grpo_lm.lm.generation import sample
    from grpo_lm.lm.logprobs import token_logprobs

    reason = fast_weights.unsupported_reason(model)
    if reason is not None:
        raise RuntimeError(f"fast_decoder does not cover this model: {reason}")
    tokens_equal, rows_equal, diffs, means = [], [], [], []
    for seed in range(seeds):
        rollouts = []
        for fast in (False, True):
            torch.manual_seed(seed)
            rollouts.append(sample(model, tokenizer, prompts, max_completion_length=completion_tokens, group_size=group, fast=fast))
        ref, ours = rollouts
        pairs = list(zip(ours.completion_id_lists(), ref.completion_id_lists()))
        tokens_equal.append(all(a == b for a, b in pairs))
        rows_equal.append(sum(a == b for a, b in pairs) / len(pairs))
        args = (ref.prompt_ids, ref.prompt_mask, ref.completion_ids, ref.completion_mask)
        real = ref.completion_mask.bool()
        with torch.no_grad():
            for g in (1, group):
                theirs, mine = (token_logprobs(model, *args, group_size=g, fast=fast)[0] for fast in (False, True))
                diff = (mine[real].float() - theirs[real].float()).abs()
                diffs.append(float(diff.max()))
                means.append(float(diff.mean()))
    return {"tokens_equal_per_seed": tokens_equal, "rows_equal_per_seed": rows_equal, "tokens_equal": all(tokens_equal),
            "logprob_max_abs_diff": max(diffs), "logprob_mean_abs_diff": statistics.mean(means), "completion_tokens_compared": int(real.sum())}


def run_fast_path(spec: dict[str, Any]) -> dict[str, Any]:
    """The fast path against transformers on ``spec['device']``, model by model (see the module docstring)."""
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from grpo_lm.lm.tasks import builtin_task_data

    device, seeds, group = torch.device(spec["device"]), spec["seeds"], 4
    tokenizer = AutoTokenizer.from_pretrained(spec["model_path"])
    prompts = [p for p in builtin_task_data(TASK)["test"]["prompt"][:16] for _ in range(group)]
    cases: list[tuple[str, str, Any]] = [
        ("builtin:tiny", "float32", lambda: AutoModelForCausalLM.from_pretrained(spec["model_path"]).eval()),
        ("builtin:tiny", "bfloat16", lambda: AutoModelForCausalLM.from_pretrained(spec["model_path"], dtype=torch.bfloat16).eval()),
        *((name, "float32", build) for name, build in random_decoders().items()),
    ]
    results = []
    for name, dtype, build in cases:
        model = build().to(device)
        r = compare_fast_path(model, tokenizer, prompts, seeds, group, completion_tokens=8)
        atol = FLOAT32_LOGPROB_ATOL if dtype == "float32" else BFLOAT16_LOGPROB_ATOL
        results.append({"model": name, "dtype": dtype, "class": type(model).__name__, "logprob_atol": atol,
                        "tokens_required_equal": dtype == "float32", **r})
        print(f"{name} {dtype}: log-prob max |diff| {r['logprob_max_abs_diff']:.2e}, tokens equal {r['tokens_equal_per_seed']}", flush=True)
        del model
    return {"rows": len(prompts), "group_size": group, "completion_tokens": 8, "seeds": seeds, "models": results}


def child(spec_path: Path) -> int:
    spec = json.loads(spec_path.read_text())
    result = run_fast_path(spec)
    Path(spec["result"]).write_text(json.dumps(result, indent=2))
    return 0


# ----------------------------------------------------------------------------------- parent ----
def run_logged(cmd: list[str], log: Path, clock: Clock) -> int:
    """Run ``cmd`` in ROOT with its output in ``log``; its exit status. Stopped (OutOfTime) when the time budget runs out."""
    if clock.left() <= 0:
        raise OutOfTime(f"not started: the {clock.budget_s:.0f} s budget was spent")
    env = {**os.environ, "TQDM_DISABLE": "1", "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        f.write(" ".join(cmd) + "\n")
        f.flush()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env=env)
        try:
            return proc.wait(timeout=max(clock.left(), 0.0))
        except subprocess.TimeoutExpired:
            # SIGTERM first: torchrun passes it on to its workers (each in a session of its own, out of reach of a
            # process-group kill), and the trainer stops at a step boundary. SIGKILL only if that hangs.
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise OutOfTime(f"stopped after {clock.elapsed():.0f} s: the {clock.budget_s:.0f} s budget ran out; see {log}") from None


def log_tail(log: Path, lines: int = 3) -> str:
    return " | ".join(line.strip() for line in log.read_text(errors="replace").splitlines()[-lines:])


def train_run(name: str, flags: list[str], args: CheckArgs, clock: Clock, launcher: list[str] | None = None) -> dict[str, Any]:
    """One ``grpo-lm train`` run of the default preset through the console script (under ``launcher`` if given); its figures."""
    work = Path(args.work_dir).resolve()
    run_dir, log = work / name, work / "logs" / f"{name}.log"
    cmd = [*(launcher or []), str(GRPO_LM), "train", "--device", args.device, "--eval_strategy", "no", "--output_dir", str(run_dir),
           "--overwrite", *flags]
    started = time.perf_counter()
    code = run_logged(cmd, log, clock)
    result: dict[str, Any] = {"command": " ".join(cmd), "exit_status": code, "log": str(log), "process_seconds": time.perf_counter() - started}
    if code != 0:
        return {**result, "error": log_tail(log)}
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    train_seconds = sum(r["step_time"] for r in rows)
    forward = next((line.strip().removeprefix("forward: ") for line in log.read_text().splitlines() if line.startswith("forward: ")), "not logged")
    return {**result, "run_dir": str(run_dir), "steps_logged": len(rows), "forward": forward,
            "initial_accuracy": summary["initial_eval"]["accuracy"], "final_accuracy": summary["final_eval"]["accuracy"],
            "num_eval_prompts": summary["num_eval_prompts"], "completions": summary["completions_sampled"],
            "train_seconds": train_seconds, "completions_per_s": summary["completions_sampled"] / train_seconds,
            "median_step_s": statistics.median(r["step_time"] for r in rows),
            "peak_mb": max(r["memory/peak_mb"] for r in rows),
            "all_finite": all(math.isfinite(r["loss"]) and math.isfinite(r["grad_norm"]) for r in rows),
            "first_step": {k: rows[0][k] for k in ("reward", "loss", "grad_norm")},
            "sharded_checkpoint": any((p / "sharded").is_dir() for p in run_dir.glob("checkpoint-*"))}


def train_check(label: str, r: dict[str, Any], steps: int) -> dict[str, Any]:
    """PASS when the run exited 0, logged ``steps`` rows and every loss and grad norm is finite."""
    if r["exit_status"] != 0:
        return check(label, False, f"exit status {r['exit_status']}: {r['error']}")
    ok = r["steps_logged"] == steps and r["all_finite"]
    return check(label, ok, f"{r['steps_logged']} of {steps} steps logged, losses and grad norms {'finite' if r['all_finite'] else 'NOT finite'}")


def check(name: str, passed: bool | None, detail: str) -> dict[str, Any]:
    """One line of the report: passed True (PASS), False (FAIL) or None (INFO: reported, not required)."""
    return {"name": name, "passed": passed, "detail": detail}


def part_fast_path(args: CheckArgs, clock: Clock, model_path: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    work = Path(args.work_dir).resolve()
    spec_path, result_path = work / "fast_path.spec.json", work / "fast_path.result.json"
    result_path.unlink(missing_ok=True)
    spec_path.write_text(json.dumps({"device": args.device, "model_path": model_path, "seeds": args.seeds, "result": str(result_path)}))
    log = work / "logs" / "fast_path.log"
    code = run_logged([sys.executable, str(Path(__file__).resolve()), "child", str(spec_path)], log, clock)
    if code != 0:
        return {"exit_status": code, "log": str(log)}, [check("fast path against transformers", False, f"exit status {code}: {log_tail(log)}")]
    result = json.loads(result_path.read_text())
    checks = []
    for m in result["models"]:
        label = f"fast path {m['model']} {m['dtype']}"
        diff = m["logprob_max_abs_diff"]
        checks.append(check(f"{label}: log-probs", diff <= m["logprob_atol"],
                            f"max |diff| {diff:.2e} (bound {m['logprob_atol']:g}), mean {m['logprob_mean_abs_diff']:.1e}"))
        seeds = ", ".join(f"{100 * share:.0f}%" for share in m["rows_equal_per_seed"])
        checks.append(check(f"{label}: sampled tokens", m["tokens_equal"] if m["tokens_required_equal"] else None,
                            f"rows sampled alike under seeds 0-{args.seeds - 1}: {seeds}"
                            + ("" if m["tokens_required_equal"] else " (reported, not required in bfloat16)")))
    return result, checks


def part_preset(args: CheckArgs, clock: Clock) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    steps, n_eval = args.budget("steps"), args.budget("num_eval_prompts")
    arms = {"float32": ["--dtype", "float32"], "bfloat16 weights": ["--dtype", "bfloat16"], "bf16 autocast": ["--bf16", "true"]}
    results, checks = {}, []
    for arm, flags in arms.items():
        name = "preset-" + arm.replace(" ", "-")
        try:
            r = train_run(name, ["--max_steps", str(steps), "--num_eval_prompts", str(n_eval), *flags], args, clock)
        except OutOfTime as exc:
            results[arm] = {"error": str(exc)}
            checks.append(check(f"default preset, {arm}", False, str(exc)))
            continue
        results[arm] = r
        checks.append(train_check(f"default preset, {arm}", r, steps))
        if r["exit_status"] == 0:
            print(f"default preset {arm}: accuracy {r['initial_accuracy']:.3f} -> {r['final_accuracy']:.3f}, "
                  f"{r['completions_per_s']:,.0f} completions/s, peak {r['peak_mb']:,.0f} MB, {r['forward']}", flush=True)
    return results, checks


def part_fsdp(args: CheckArgs, clock: Clock) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    steps = args.budget("fsdp_steps")
    launcher = [str(TORCHRUN), "--standalone", "--nproc_per_node", "1"]
    common = ["--max_steps", str(steps), "--num_eval_prompts", "8", "--fast_decoder", "false"]
    results: dict[str, Any] = {}
    for arm, flags in (("unsharded", []), ("fsdp full_shard", ["--fsdp", "full_shard"])):
        results[arm] = train_run("fsdp-" + arm.replace(" ", "-"), [*common, *flags], args, clock, launcher)
    checks = [train_check(f"torchrun 1 process, {arm}", r, steps) for arm, r in results.items()]
    plain, sharded = results["unsharded"], results["fsdp full_shard"]
    if plain["exit_status"] != 0 or sharded["exit_status"] != 0:
        return results, checks
    from transformers import AutoModelForCausalLM

    checks.append(check("fsdp run sharded", sharded["sharded_checkpoint"] and not plain["sharded_checkpoint"],
                        "its checkpoint holds DCP shards (checkpoint-N/sharded/), the unsharded run's does not"
                        if sharded["sharded_checkpoint"] and not plain["sharded_checkpoint"] else
                        f"DCP shards in the sharded run's checkpoint: {sharded['sharded_checkpoint']}, in the unsharded one's: "
                        f"{plain['sharded_checkpoint']}"))
    try:
        AutoModelForCausalLM.from_pretrained(Path(sharded["run_dir"]) / "final")
        checks.append(check("fsdp final/ loads with AutoModelForCausalLM", True, "loaded"))
    except (OSError, ValueError) as exc:
        checks.append(check("fsdp final/ loads with AutoModelForCausalLM", False, str(exc).splitlines()[0]))
    a, b = plain["first_step"], sharded["first_step"]
    close = a["reward"] == b["reward"] and all(math.isclose(a[k], b[k], rel_tol=FSDP_FIRST_STEP_RTOL, abs_tol=1e-7) for k in ("loss", "grad_norm"))
    checks.append(check("fsdp first step is the unsharded one", close,
                        f"reward {b['reward']:.4f} vs {a['reward']:.4f}, loss {b['loss']:.6g} vs {a['loss']:.6g}, "
                        f"grad norm {b['grad_norm']:.6g} vs {a['grad_norm']:.6g} (rel bound {FSDP_FIRST_STEP_RTOL:g})"))
    results["peak_mb_ratio_fsdp_over_unsharded"] = sharded["peak_mb"] / plain["peak_mb"]
    checks.append(check("fsdp peak memory", None, f"{sharded['peak_mb']:,.1f} MB sharded vs {plain['peak_mb']:,.1f} MB unsharded "
                                                  f"({results['peak_mb_ratio_fsdp_over_unsharded']:.2f}x; 1 process shards nothing)"))
    return results, checks


def environment(device: str) -> dict[str, Any]:
    """The machine and library versions the figures come from."""
    import torch
    import transformers

    env: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform(), "torch": torch.__version__,
                           "transformers": transformers.__version__, "cuda": torch.version.cuda, "cpu_count": os.cpu_count()}
    if device == "cuda":
        props, nccl = torch.cuda.get_device_properties(0), torch.cuda.nccl.version()  # a tuple in torch >= 1.13, an int before
        env.update({"device_name": props.name, "device_memory_gb": props.total_memory / 1e9, "device_count": torch.cuda.device_count(),
                    "cudnn": torch.backends.cudnn.version(), "nccl": ".".join(map(str, nccl)) if isinstance(nccl, tuple) else str(nccl),
                    "driver": driver_version(), "tf32_matmul": torch.backends.cuda.matmul.allow_tf32,
                    "float32_matmul_precision": torch.get_float32_matmul_precision()})
    else:
        cpuinfo = Path("/proc/cpuinfo")
        text = cpuinfo.read_text() if cpuinfo.is_file() else ""
        names = [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")]
        env["device_name"] = f"CPU: {names[0] if names else platform.processor() or platform.machine()}"
    return env


def driver_version() -> str:
    """The NVIDIA driver's version, from nvidia-smi where it is installed."""
    if shutil.which("nvidia-smi") is None:
        return "unknown (no nvidia-smi)"
    done = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"], capture_output=True, text=True)
    return done.stdout.strip().splitlines()[0] if done.returncode == 0 and done.stdout.strip() else "unknown (nvidia-smi gave nothing)"


def code_state() -> dict[str, Any]:
    def git(*cmd: str) -> str:
        done = subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True)
        return done.stdout.rstrip() if done.returncode == 0 else ""

    return {"commit": git("rev-parse", "HEAD"), "uncommitted_in_grpo_lm": git("status", "--porcelain", "grpo_lm", "reward_fns").splitlines()}


def fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def markdown(report: dict[str, Any]) -> str:
    env, s, code = report["environment"], report["settings"], report["code"]
    lines = [f"# GPU check: {env['device_name']}", "",
             f"{report['date']}; torch {env['torch']}, CUDA {env['cuda']}" + (f", cuDNN {env['cudnn']}, NCCL {env['nccl']}, driver {env['driver']}"
                                                                             if "nccl" in env else "")
             + f", transformers {env['transformers']}, Python {env['python']}. Commit {code['commit'][:10]}"
             + (f", with uncommitted changes to {', '.join(x.split()[-1] for x in code['uncommitted_in_grpo_lm'])}"
                if code["uncommitted_in_grpo_lm"] else "") + ".",
             f"Command: `{report['command']}` ({report['wall_seconds']:.0f} s of the {s['time_budget_s']:.0f} s budget). "
             "The method is in the docstring of scripts/gpu_check.py.", "", "## Checks", ""]
    for c in report["checks"]:
        lines.append(f"- **{'INFO' if c['passed'] is None else 'PASS' if c['passed'] else 'FAIL'}** {c['name']}: {c['detail']}")
    lines.append(f"- {'**PASS**' if report['passed'] else '**FAIL**'} overall" + ("" if report["complete"] else " (not every part ran)"))
    if report["prepare"]:
        lines += ["", f"Prepare: builtin:tiny at {report['prepare']['model_path']} ({report['prepare']['seconds']:.1f} s, the warm start "
                  "included when it was not cached)."]
    preset = report["parts"].get("default preset")
    if preset:
        lines += ["", f"## Default preset, {s['steps']} steps, {s['num_eval_prompts']} held-out prompts", "",
                  "| arm | held-out accuracy before -> after | completions/s | median step s | peak memory/peak_mb | forward |",
                  "|---|---|---|---|---|---|"]
        for arm, r in preset.items():
            if r.get("exit_status") == 0:
                lines.append(f"| {arm} | {r['initial_accuracy']:.3f} -> {r['final_accuracy']:.3f} | {r['completions_per_s']:,.0f} | "
                             f"{r['median_step_s']:.3f} | {r['peak_mb']:,.1f} | {r['forward']} |")
            else:
                lines.append(f"| {arm} | failed: {r.get('error', '')} | | | | |")
    fast = report["parts"].get("fast path")
    if fast and "models" in fast:
        lines += ["", f"## Fast path against transformers ({fast['rows']} rows = 16 prompts x G {fast['group_size']}, "
                  f"{fast['completion_tokens']} tokens, seeds 0-{fast['seeds'] - 1})", "",
                  "| model | dtype | log-prob max abs diff | mean abs diff | bound | rows sampled alike, per seed |", "|---|---|---|---|---|---|"]
        for m in fast["models"]:
            lines.append(f"| {m['model']} ({m['class']}) | {m['dtype']} | {m['logprob_max_abs_diff']:.2e} | {m['logprob_mean_abs_diff']:.1e} | "
                         f"{m['logprob_atol']:g} | {', '.join(f'{100 * x:.0f}%' for x in m['rows_equal_per_seed'])} |")
    fsdp = report["parts"].get("fsdp")
    if fsdp:
        lines += ["", f"## FSDP2 on one process ({s['fsdp_steps']} steps, torchrun --nproc_per_node 1, fast_decoder false)", "",
                  "| run | completions/s | median step s | peak memory/peak_mb |", "|---|---|---|---|"]
        for arm in ("unsharded", "fsdp full_shard"):
            r = fsdp.get(arm, {})
            lines.append(f"| {arm} | {fmt(r.get('completions_per_s'), ',.0f')} | {fmt(r.get('median_step_s'), '.3f')} | "
                         f"{fmt(r.get('peak_mb'), ',.1f')} |")
    lines += ["", "Commands (each child's log is under work_dir/logs):", ""]
    for part in (preset or {}), (fsdp or {}):
        lines += [f"- `{r['command']}`" for r in part.values() if isinstance(r, dict) and "command" in r]
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], out: Path, clock: Clock) -> None:
    """gpu.json and gpu.md as they stand (rewritten after every part)."""
    report["wall_seconds"] = clock.elapsed()
    gated = [c["passed"] for c in report["checks"] if c["passed"] is not None]
    report["passed"] = report["complete"] and all(gated)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "gpu.md").write_text(markdown(report))


def validate(args: CheckArgs) -> None:
    from grpo_lm.errors import ConfigError

    for name in ("steps", "fsdp_steps", "num_eval_prompts"):
        if args.budget(name) < 1:
            raise ConfigError(f"{name}: must be >= 1, got {getattr(args, name)}")
    if args.seeds < 1:
        raise ConfigError(f"seeds: must be >= 1, got {args.seeds}")
    for name, found in (("grpo-lm", GRPO_LM), ("torchrun", TORCHRUN)):
        if found is None:
            raise ConfigError(f"{name}: no such console script beside {sys.executable} or on PATH; install the project "
                              "(pip install -e . in a venv) or put the bin/ folder holding it on PATH")
    if args.device == "cpu" and Path(args.out).resolve() == (ROOT / "benchmarks").resolve():
        raise ConfigError("out: --device cpu is a smoke test and must not write benchmarks/gpu.md; pass --out elsewhere, e.g. --out /tmp/gpu_check")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"device: cuda, but torch {torch.__version__} sees no GPU (CUDA build: {torch.version.cuda}); run where one is, "
                              "or --device cpu --out /tmp/gpu_check for the smoke test")


def main(argv: list[str]) -> int:
    if argv[:1] == ["child"]:
        return child(Path(argv[1]))
    from grpo_lm.argparsing import parse_args
    from grpo_lm.errors import ConfigError

    try:
        args = parse_args(CheckArgs, argv, "gpu_check.py", __doc__.split("\n\n")[0])
        validate(args)
    except ConfigError as exc:
        print(f"gpu_check.py: error: {exc}", file=sys.stderr)
        return 2
    clock, out = Clock(args.time_budget_s), Path(args.out)
    Path(args.work_dir).mkdir(parents=True, exist_ok=True)
    settings = {**asdict(args), **{name: args.budget(name) for name in BUDGETS[args.device]}}
    report: dict[str, Any] = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "environment": environment(args.device),
                              "code": code_state(),
                              "command": " ".join(["python", "scripts/gpu_check.py", *argv]), "settings": settings, "prepare": {},
                              "parts": {}, "checks": [], "complete": False}

    from grpo_lm.config import GRPOConfig
    from grpo_lm.lm.models import resolve_model_path
    from grpo_lm.lm.tasks import builtin_task_data

    started, defaults = time.perf_counter(), GRPOConfig()
    defaults.apply_presets()  # the built-in task's values (max_completion_length 8), as `grpo-lm train` takes them
    model_path = resolve_model_path("builtin:tiny", train=builtin_task_data(TASK)["train"], data_key=f"task:{TASK}",
                                    warmstart_target_accuracy=defaults.warmstart_target_accuracy,
                                    warmstart_max_steps=defaults.warmstart_max_steps, max_completion_length=defaults.max_completion_length)
    report["prepare"] = {"model_path": model_path, "seconds": time.perf_counter() - started}
    # The cheap comparison first, then the preset's three runs, then FSDP2: what a shortened run still covers.
    parts = {"fast path": lambda: part_fast_path(args, clock, model_path), "default preset": lambda: part_preset(args, clock),
             "fsdp": lambda: part_fsdp(args, clock)}
    complete = True
    for name, run in parts.items():
        print(f"[{clock.elapsed():5.0f} s] {name} ...", flush=True)
        try:
            result, checks = run()
        except OutOfTime as exc:
            result, checks, complete = {"error": str(exc)}, [check(name, False, str(exc))], False
        report["parts"][name] = result
        report["checks"] += checks
        write_report(report, out, clock)
    report["complete"] = complete
    write_report(report, out, clock)
    for c in report["checks"]:
        print(f"{'INFO' if c['passed'] is None else 'PASS' if c['passed'] else 'FAIL'} {c['name']}: {c['detail']}")
    print(f"{'PASS' if report['passed'] else 'FAIL'} overall, {report['wall_seconds']:.0f} s; wrote {out / 'gpu.md'} and {out / 'gpu.json'}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
