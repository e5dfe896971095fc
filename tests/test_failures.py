"""What a user sees when something goes wrong in LM mode: one line, a clear exit status, nothing of theirs lost.

Bad input is refused through the CLI before any heavy work, with exit status 2, exactly one line on
stderr naming the field or file, and the output directory exactly as it was. Runtime faults (a
NaN or inf loss or gradient) skip the update and stop the run with its checkpoint intact. Loads
are safe by default: weights from safetensors, trainer state with ``torch.load(weights_only=True)``.
"""

import ast
import json
import random
import shutil
import signal
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from support import OLD_DEFAULTS, broken_policy_loss, quiet, snapshot, write
from transformers import AutoModelForCausalLM, AutoTokenizer

import grpo_lm.lm.update as update_module
from grpo_lm.checkpoints import StopSignals, load_trainer_state, rng_state, save_checkpoint, set_rng_state
from grpo_lm.cli import main
from grpo_lm.config import GRPOConfig
from grpo_lm.lm.models import load_model_and_tokenizer
from grpo_lm.lm.trainer import GRPOTrainer

REPO = Path(__file__).resolve().parent.parent


def jsonl(path: Path, rows: list[dict]) -> Path:
    return write(path, "".join(json.dumps(r) + "\n" for r in rows))


def copy_model(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


class Evil:
    """Unpickling this touches a file: what a tampered trainer_state.pt would do with a full pickle load."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def tampered_checkpoint(tmp: Path, model: Path, data: Path, out: Path) -> list[str]:
    copy_model(model, out / "checkpoint-1" / "model")
    torch.save({"step": 1, "payload": Evil(tmp / "pwned")}, out / "checkpoint-1" / "trainer_state.pt")
    return ["--resume"]


# Each row: how to set it up (given tmp dir, model dir, data file, output dir; returns extra argv) and
# what the one line must say. Every row's output dir already holds a user's file that must survive.
Setup = Callable[[Path, Path, Path, Path], list[str]]
BAD_INPUTS: list[tuple[str, Setup, str]] = [
    ("malformed_yaml", lambda t, m, d, o: ["--config", str(write(t / "bad.yaml", "beta: [1, 2\n"))],
     "bad.yaml: malformed YAML at line 2"),
    ("unknown_flag", lambda t, m, d, o: ["--num_generation", "4"],
     "command line: unknown option 'num_generation'; did you mean 'num_generations'?"),
    ("unknown_yaml_key", lambda t, m, d, o: ["--config", str(write(t / "typo.yaml", "learning_rte: 1.0\n"))],
     "unknown option 'learning_rte'; did you mean 'learning_rate'?"),
    ("wrong_type_flag", lambda t, m, d, o: ["--num_generations", "four"], "num_generations: expected int, got 'four'"),
    ("wrong_type_yaml", lambda t, m, d, o: ["--config", str(write(t / "type.yaml", "epsilon: [0.2]\n"))],
     "epsilon: expected float, got [0.2]"),
    ("num_generations_1", lambda t, m, d, o: ["--num_generations", "1"], "num_generations: a group needs at least 2 completions"),
    ("negative_learning_rate", lambda t, m, d, o: ["--learning_rate", "-1e-3"], "learning_rate: must be > 0, got -0.001"),
    ("nan_learning_rate", lambda t, m, d, o: ["--learning_rate", "nan"], "learning_rate: expected a finite number"),
    ("epsilon_0", lambda t, m, d, o: ["--epsilon", "0"], "epsilon: must be > 0, got 0.0"),
    ("max_nonfinite_steps_0", lambda t, m, d, o: ["--max_nonfinite_steps", "0"], "max_nonfinite_steps: must be >= 1, got 0"),
    ("micro_batch_splits_groups", lambda t, m, d, o: ["--loss_type", "reg_grpo", "--micro_batch_size", "3"],
     "micro_batch_size: reg_grpo standardises within groups, so it must be a multiple of num_generations (2)"),
    ("seed_out_of_range", lambda t, m, d, o: ["--seed", "-1"], "seed: must be in [0, 2**32 - 1]"),
    ("missing_model_path", lambda t, m, d, o: ["--model_name_or_path", str(t / "no_such_model")],
     "no_such_model' is not a model directory (no config.json there)"),
    ("pickle_only_weights", lambda t, m, d, o: ["--model_name_or_path", str(pickle_only_model(m, t / "bin_model"))],
     "bin_model' has only pickled pytorch_model.bin weights, which can run code when loaded"),
    ("dataset_without_columns", lambda t, m, d, o: ["--dataset_name", str(jsonl(t / "qa.jsonl", [{"question": "q", "solution": "a"}] * 4))],
     "prompt_column: '{t}/qa.jsonl' has no column 'prompt'; its columns are question, solution"),
    ("answer_column_renamed_wrong", lambda t, m, d, o: ["--answer_column", "label"],
     "answer_column: '{d}' has no column 'label'; its columns are prompt, answer, source"),
    ("empty_file", lambda t, m, d, o: ["--dataset_name", str(write(t / "empty.jsonl", ""))], "dataset_name: '{t}/empty.jsonl' is empty"),
    ("blank_lines_file", lambda t, m, d, o: ["--dataset_name", str(write(t / "blank.jsonl", "\n \n"))], "dataset_name: '{t}/blank.jsonl' is empty"),
    ("header_only_csv", lambda t, m, d, o: ["--dataset_name", str(write(t / "h.csv", "prompt,answer\n"))], "dataset_name: '{t}/h.csv' is empty"),
    ("empty_parquet", lambda t, m, d, o: ["--dataset_name", empty_parquet(t / "e.parquet")], "dataset_name: '{t}/e.parquet' is empty"),
    ("prompt_over_max_prompt_length", lambda t, m, d, o: ["--max_prompt_length", "64",
                                                          "--dataset_name", str(jsonl(t / "long.jsonl", [{"prompt": "x" * 70, "answer": "1"}] * 4))],
     "max_prompt_length: train row 0 has a 70-token prompt; raise max_prompt_length or shorten it"),
    ("prompt_over_model_context", lambda t, m, d, o: ["--max_prompt_length", "1000", "--dataset_name",
                                                      str(jsonl(t / "long.jsonl", [{"prompt": "x" * 130, "answer": "1"}] * 4))],
     "max_completion_length: train row 0 has a 130-token prompt, which with 3 completion tokens passes the model's 128-token context"),
    ("reward_file_missing", lambda t, m, d, o: ["--reward_funcs", f"{t}/nope.py:score"], "reward_funcs: '{t}/nope.py:score': no such file"),
    ("reward_not_callable", lambda t, m, d, o: ["--reward_funcs", f"{write(t / 'const.py', 'score = 3')}:score"],
     "reward_funcs: '{t}/const.py:score' is a int, not a callable reward function"),
    ("existing_run_refused", lambda t, m, d, o: write(o / "metrics.jsonl", '{"step": 1}\n') and [],
     "output_dir: '{o}' already holds a run; pass --resume to continue it or --overwrite to replace it"),
    ("resume_without_checkpoint", lambda t, m, d, o: ["--resume"], "resume: '{o}' has no checkpoint to resume from"),
    ("tampered_checkpoint", tampered_checkpoint, "resume: '{o}/checkpoint-1/trainer_state.pt' holds objects other than tensors"),
]


def pickle_only_model(model: Path, dst: Path) -> Path:
    """The tiny model with its weights as a pickled pytorch_model.bin instead of safetensors."""
    copy_model(model, dst)
    state = AutoModelForCausalLM.from_pretrained(dst).state_dict()
    (dst / "model.safetensors").unlink()
    torch.save(state, dst / "pytorch_model.bin")
    return dst


def empty_parquet(path: Path) -> str:
    pq.write_table(pa.table({"prompt": pa.array([], pa.string()), "answer": pa.array([], pa.string())}), path)
    return str(path)


@pytest.mark.parametrize("setup, message", [pytest.param(s, m, id=i) for i, s, m in BAD_INPUTS])
def test_bad_input_is_one_line_exit_2_and_touches_nothing(setup, message, tiny_model_dir, sevens_jsonl, tmp_path, capsys):
    out = tmp_path / "out"
    write(out / "notes.txt", "the user's own file\n")
    extra = setup(tmp_path, tiny_model_dir, sevens_jsonl, out)
    before = snapshot(out)
    args = ["train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(out),
            "--num_generations", "2", "--prompts_per_step", "2", "--max_steps", "2", "--num_eval_prompts", "2",
            "--max_completion_length", "3", *extra]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith("grpo-lm train: error: ") and "Traceback" not in err
    assert message.format(t=tmp_path, d=sevens_jsonl, o=out) in err
    assert snapshot(out) == before
    assert not (tmp_path / "pwned").exists()  # the tampered checkpoint was never unpickled


def test_tokenizer_without_pad_token_pads_with_eos(tiny_model_dir, sevens_jsonl, tmp_path):
    model_dir = copy_model(tiny_model_dir, tmp_path / "no_pad")
    tokenizer = AutoTokenizer.from_pretrained(model_dir)
    tokenizer.pad_token = None
    tokenizer.save_pretrained(model_dir)
    assert AutoTokenizer.from_pretrained(model_dir).pad_token_id is None
    _, loaded = load_model_and_tokenizer(str(model_dir))
    assert loaded.pad_token_id == loaded.eos_token_id is not None and loaded.padding_side == "left"
    assert main(["train", "--model_name_or_path", str(model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(tmp_path / "run"),
                 "--num_generations", "2", "--prompts_per_step", "2", "--max_steps", "1", "--num_eval_prompts", "2",
                 "--max_completion_length", "3"]) == 0


# ------------------------------------------------------------------------------ runtime faults ----
def fault_config(model_dir: Path, data: Path, out: Path, **overrides: object) -> GRPOConfig:
    """A short run whose rewards vary within groups (length_penalty), so a real update moves the weights."""
    base = {**OLD_DEFAULTS, **dict(model_name_or_path=str(model_dir), dataset_name=str(data), output_dir=str(out), reward_funcs=["length_penalty"],
                num_generations=4, prompts_per_step=4, max_completion_length=4, max_steps=4, num_eval_prompts=4, eval_strategy="no",
                save_steps=2, log_completions_steps=0, learning_rate=3e-3, warmup_steps=0, seed=0)}
    base.update(overrides)
    return GRPOConfig(**base)


@pytest.mark.parametrize("kind", ["loss", "gradient"])
def test_nonfinite_update_is_skipped_and_counted(kind, tiny_model_dir, sevens_jsonl, tmp_path, monkeypatch):
    trainer = GRPOTrainer(args=fault_config(tiny_model_dir, sevens_jsonl, tmp_path / "run"), log=quiet)
    rollout, batch = trainer.generate_and_score()
    assert batch["advantages"].abs().sum() > 0
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    with monkeypatch.context() as m:
        m.setattr(update_module, "policy_loss", broken_policy_loss(update_module.policy_loss, kind))
        losses = trainer.optimize(rollout, batch["advantages"])
    assert losses["nonfinite_skipped"] == 1 and trainer.updater.nonfinite_streak == 1
    assert all(torch.equal(before[k], v) for k, v in trainer.model.state_dict().items())  # no update, no NaN written
    assert trainer.updater.scheduler.last_epoch == 0 and not trainer.updater.optimizer.state_dict()["state"]
    assert all(p.grad is None for p in trainer.model.parameters())
    # The same batch with the fault gone is a real update, and the streak is over.
    losses = trainer.optimize(rollout, batch["advantages"])
    assert losses["nonfinite_skipped"] == 0 and trainer.updater.nonfinite_streak == 0
    assert not all(torch.equal(before[k], v) for k, v in trainer.model.state_dict().items())


def test_nonfinite_streak_stops_the_run_with_its_checkpoint(tiny_model_dir, sevens_jsonl, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    args = ["train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(out),
            "--reward_funcs", "length_penalty", "--num_generations", "4", "--prompts_per_step", "4", "--max_completion_length", "4",
            "--max_steps", "8", "--num_eval_prompts", "4", "--eval_strategy", "no", "--save_steps", "2", "--max_nonfinite_steps", "2",
            "--logging_steps", "1"]
    with monkeypatch.context() as m:
        m.setattr(update_module, "policy_loss", broken_policy_loss(update_module.policy_loss, "loss", from_call=3))  # steps 3 and 4 are NaN
        assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"grpo-lm train: error: max_nonfinite_steps: 2 optimizer updates in a row (through step 4) had a NaN or inf loss "
                       f"or gradient and were skipped, so the run stopped; {out}/checkpoint-2 is intact. Lower learning_rate, use dtype "
                       "float32, or raise max_nonfinite_steps")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["nonfinite_skipped"], r["loss"] is None) for r in rows] == [(1, 0, False), (2, 0, False), (3, 1, True), (4, 1, True)]
    assert sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-2"]
    assert load_trainer_state(out / "checkpoint-2")["step"] == 2
    weights = AutoModelForCausalLM.from_pretrained(out / "checkpoint-2" / "model").state_dict()
    assert all(torch.isfinite(w).all() for w in weights.values())
    # Once the fault is gone, --resume finishes the run from checkpoint-2.
    assert main([*args, "--resume"]) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 9)) and all(r["nonfinite_skipped"] == 0 for r in rows)


def test_first_signal_is_deferred_and_a_second_acts_as_before():
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with StopSignals() as stop:
        assert signal.getsignal(signal.SIGINT) != previous[signal.SIGINT]
        signal.raise_signal(signal.SIGTERM)  # would end the process, were it not deferred
        assert stop.requested == signal.SIGTERM
        assert {s: signal.getsignal(s) for s in previous} == previous  # so a second signal acts at once
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as for a background job of a non-interactive shell
    try:
        with StopSignals():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous[signal.SIGINT])


# ---------------------------------------------------------------------------- safe loading ----
def test_trainer_state_is_plain_data_and_restores_every_rng(tiny_model_dir, tmp_path):
    model, tokenizer = load_model_and_tokenizer(str(tiny_model_dir))
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    np.random.standard_normal()  # leaves a cached Gaussian in NumPy's state, which must survive too
    path = save_checkpoint(tmp_path, 1, model, tokenizer, {"step": 1}, keep=0)
    expected = (random.random(), np.random.standard_normal(3).tolist(), torch.rand(3).tolist())
    state = torch.load(path / "trainer_state.pt", weights_only=True)  # raises if anything in it needs a full unpickle
    set_rng_state(state["rng"])
    assert (random.random(), np.random.standard_normal(3).tolist(), torch.rand(3).tolist()) == expected
    assert state["rng"].keys() == rng_state().keys()


def test_every_torch_load_is_weights_only():
    """A static check over the package, the reward functions and the scripts, so a new call cannot slip in."""
    calls = []
    for path in sorted(p for d in ("grpo_lm", "reward_fns", "scripts") for p in (REPO / d).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "torch.load":
                safe = any(k.arg == "weights_only" and isinstance(k.value, ast.Constant) and k.value.value is True for k in node.keywords)
                calls.append((str(path.relative_to(REPO)), node.lineno, safe))
    assert calls and all(safe for *_, safe in calls), calls



def test_hub_id_without_a_hub_fails_at_once_with_one_line(tiny_model_dir, sevens_jsonl, tmp_path, capsys, monkeypatch):
    """No network: the hub id is looked up in the local hub cache only, not retried against the hub for ~50 s."""
    import grpo_lm.lm.models as models

    calls = []
    real = models.AutoModelForCausalLM.from_pretrained

    def spy(*args, **kwargs):
        calls.append(kwargs.get("local_files_only"))
        return real(*args, **kwargs)

    monkeypatch.setattr(models, "hub_reachable", lambda timeout=3.0: False)
    monkeypatch.setattr(models.AutoModelForCausalLM, "from_pretrained", spy)
    args = ["eval", "--model_name_or_path", "someorg/some-model", "--dataset_name", str(sevens_jsonl), "--num_eval_prompts", "2"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the hub cannot be reached from here and it is not in the local hub cache" in err, err
    # A local directory is never treated as offline-only, whatever the network.
    models.load_model_and_tokenizer(str(tiny_model_dir))
    assert calls[-1] is False
