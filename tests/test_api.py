"""The Python API as a TRL user writes it: GRPOConfig with TRL's names, GRPOTrainer(model, reward_funcs, args, train_dataset),
conversational prompts through a chat template, and the one-line errors of bad input (nothing written)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from datasets import Dataset
from support import snapshot, write

from grpo_lm import ConfigError, GRPOConfig, GRPOTrainer

SEEN: dict[str, list] = {}  # what the reward functions were called with, by function


def completion_length(completion_ids, **kwargs):
    """A plain reward: it reads only the token ids, so it runs on any data."""
    SEEN.setdefault("completion_length", []).append(kwargs)
    return [len(ids) / 10 for ids in completion_ids]


def has_digit(completions, prompts, **kwargs):
    """A reward written for TRL's conversational format, as TRL's docs write one."""
    SEEN.setdefault("has_digit", []).append({"completions": completions, "prompts": prompts, **kwargs})
    return [float(any(ch.isdigit() for ch in completion[0]["content"])) for completion in completions]


def digit_text(completions, **kwargs):
    """The same reward for plain-text data."""
    return [float(any(ch.isdigit() for ch in completion)) for completion in completions]


def chat_rows(n: int) -> list[dict]:
    return [{"prompt": [{"role": "system", "content": "Answer with a number."}, {"role": "user", "content": f"What is {i}+{i % 7}?"}],
             "answer": str(i + i % 7)} for i in range(n)]


def trl_config(out: Path, **overrides) -> GRPOConfig:
    """A config as TRL's docs write one, with the CPU settings a TRL user passes on a machine without a GPU."""
    kw = dict(output_dir=str(out), per_device_train_batch_size=8, num_generations=4, max_completion_length=6, max_steps=3,
              logging_steps=1, report_to="none", use_cpu=True, bf16=False, learning_rate=1e-3, eval_strategy="no", num_eval_prompts=4)
    return GRPOConfig(**{**kw, **overrides})


def test_trl_script_trains_a_chat_model_on_conversations(tmp_path, tiny_chat_model_dir):
    """TRL's script shape on a Qwen2 chat model: the prompts are rendered with its ChatML template, the conversational
    reward gets TRL's message lists, and the run writes the CLI's outputs."""
    SEEN.clear()
    out = tmp_path / "run"
    args = trl_config(out)
    assert args.prompts_per_step == 2  # 8 completions on 1 process / G 4, as TRL's per-device batch
    trainer = GRPOTrainer(model=str(tiny_chat_model_dir), reward_funcs=[completion_length, has_digit], args=args,
                          train_dataset=Dataset.from_list(chat_rows(24)))
    summary = trainer.train()
    assert summary["steps"] == 3 and summary["rewards"] == ["completion_length", "has_digit"]
    assert {"metrics.jsonl", "summary.json", "completions.jsonl", "training_curves.png", "final"} <= {p.name for p in out.iterdir()}
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3] and {"rewards/has_digit/mean", "rewards/completion_length/mean", "accuracy"} <= set(rows[0])
    call = SEEN["has_digit"][1]  # the first training step's (the 0th is the initial evaluation's)
    assert len(call["completions"]) == 8 and all(c == [{"role": "assistant", "content": c[0]["content"]}] for c in call["completions"])
    assert call["prompts"][0][1] == {"role": "user", "content": call["prompts"][0][1]["content"]} and "answer" in call
    logged = json.loads((out / "completions.jsonl").read_text().splitlines()[0])
    assert logged["prompt"][0]["role"] == "system"  # the messages, as the dataset has them
    # The model saw the template's text: the rollout's prompt decodes to ChatML.
    from transformers import AutoModelForCausalLM, AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(out / "final")
    assert tokenizer.chat_template and AutoModelForCausalLM.from_pretrained(out / "final") is not None
    rollout, _ = trainer.sampler.sample_groups(chat_rows(1), step=0)
    assert tokenizer.decode(rollout.prompt_ids[0][rollout.prompt_mask[0].bool()]).endswith("<|im_start|>assistant\n")


def test_same_script_on_plain_text(tmp_path, tiny_chat_model_dir):
    """The same script on a plain-text dataset: no template, and rewards get strings (today's contract)."""
    SEEN.clear()
    data = Dataset.from_list([{"prompt": f"{i}+{i % 7}=", "answer": str(i + i % 7)} for i in range(24)])
    summary = GRPOTrainer(model=str(tiny_chat_model_dir), reward_funcs=[completion_length, digit_text], args=trl_config(tmp_path / "run"),
                          train_dataset=data).train()
    assert summary["steps"] == 3 and "accuracy" in summary["final_eval"]


def test_loaded_model_peft_config_and_eval_dataset_without_answers(tmp_path, tiny_chat_model_dir):
    """A loaded PreTrainedModel with its tokenizer as processing_class, a peft LoraConfig, an eval_dataset, a single callable
    reward, and data without an answer column: the run trains on the reward alone and reports no accuracy."""
    from peft import LoraConfig
    from transformers import AutoModelForCausalLM, AutoTokenizer

    model = AutoModelForCausalLM.from_pretrained(tiny_chat_model_dir)
    tokenizer = AutoTokenizer.from_pretrained(tiny_chat_model_dir)
    prompts = [{"prompt": r["prompt"]} for r in chat_rows(20)]
    out = tmp_path / "run"
    summary = GRPOTrainer(model=model, reward_funcs=has_digit, args=trl_config(out, max_steps=2), train_dataset=Dataset.from_list(prompts[:16]),
                          eval_dataset=Dataset.from_list(prompts[16:]), processing_class=tokenizer,
                          peft_config=LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"], task_type="CAUSAL_LM")).train()
    assert set(summary["final_eval"]) == {"reward_mean", "rewards/has_digit/mean"} and summary["num_eval_prompts"] == 4
    assert summary["config"]["use_peft"] and summary["config"]["lora_r"] == 4
    assert "accuracy" not in json.loads((out / "metrics.jsonl").read_text().splitlines()[0])


def test_trl_names_mean_what_they_mean_in_trl(monkeypatch):
    """per_device_train_batch_size counts completions per process; num_train_epochs and warmup_ratio set the length and warm-up."""
    monkeypatch.setenv("WORLD_SIZE", "2")
    cfg = GRPOConfig(per_device_train_batch_size=8, num_generations=4, gradient_accumulation_steps=2, num_train_epochs=2.0,
                     warmup_ratio=0.1, activation_checkpointing=True, scale_rewards=False, report_to=["tensorboard"])
    assert cfg.prompts_per_step == 8 * 2 * 2 // 4
    assert (cfg.gradient_checkpointing, cfg.scale_rewards, cfg.report_to) == (True, "none", "tensorboard")
    cfg.resolve_max_steps(100)
    assert cfg.max_steps == 25 and cfg.num_warmup_updates() == 3  # ceil(2 x 100 / 8); ceil(0.1 x 25)
    explicit = GRPOConfig(max_steps=7, num_train_epochs=2.0)
    explicit.resolve_max_steps(100)
    assert explicit.max_steps == 7  # a max_steps you set wins, as in TRL
    assert GRPOConfig(use_vllm=False, logging_first_step=False) == GRPOConfig()  # TRL options at TRL's default change nothing


def test_logging_steps_writes_the_mean_of_the_steps_since_the_last_row(tmp_path, tiny_chat_model_dir):
    out = tmp_path / "run"
    GRPOTrainer(model=str(tiny_chat_model_dir), reward_funcs=completion_length, args=trl_config(out, max_steps=5, logging_steps=2),
                train_dataset=Dataset.from_list(chat_rows(24))).train()
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 5]  # every 2 steps, and the last


@pytest.mark.parametrize("make, message", [
    (lambda d: dict(args=trl_config(d / "run"), train_dataset=Dataset.from_list(chat_rows(8)), no_template=True),
     "has no chat template, so conversational prompts cannot be rendered"),
    (lambda d: dict(args=trl_config(d / "run"), train_dataset=Dataset.from_list([{"prompt": [{"role": "user"}], "answer": "1"}] * 8)),
     "message 0 has no 'content'"),
    (lambda d: dict(args=trl_config(d / "run"), train_dataset=Dataset.from_list([{"prompt": [{"content": "hi"}], "answer": "1"}] * 8)),
     "message 0 has no 'role'"),
    (lambda d: dict(args=trl_config(d / "run"), train_dataset=Dataset.from_list(chat_rows(8)), reward_funcs=[has_digit, 3]),
     "reward_funcs: entry 1 is a int (3), neither a callable nor a reward name"),
    (lambda d: dict(args=trl_config(d / "run"), train_dataset=Dataset.from_list(chat_rows(8)), reward_funcs="no_such_reward"),
     "reward_funcs: unknown reward function 'no_such_reward'"),
])
def test_bad_input_is_one_config_error_and_writes_nothing(tmp_path, tiny_chat_model_dir, make, message):
    kw = make(tmp_path)
    if kw.pop("no_template", False):
        from transformers import AutoTokenizer

        tokenizer = AutoTokenizer.from_pretrained(tiny_chat_model_dir)
        tokenizer.chat_template = None
        kw["processing_class"] = tokenizer
    kw.setdefault("reward_funcs", has_digit)
    before = snapshot(tmp_path)
    with pytest.raises(ConfigError, match=re.escape(message)) as info:
        GRPOTrainer(model=str(tiny_chat_model_dir), **kw)
    assert "\n" not in str(info.value)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("kw, message", [
    (dict(use_vllm=True), "use_vllm: a TRL GRPOConfig option that grpo-lm does not take .vLLM is a CUDA inference server"),
    (dict(lr_scheduler_type="polynomial"), "lr_scheduler_type: 'polynomial' is a TRL variant that grpo-lm does not implement"),
    (dict(lerning_rate=1e-3), "unknown option 'lerning_rate'; did you mean 'learning_rate'"),
    (dict(per_device_train_batch_size=6), "per_device_train_batch_size: 6 completions"),
    (dict(prompts_per_step=4, per_device_train_batch_size=16), "set one of them"),
])
def test_trl_options_we_do_not_implement_are_refused_by_name(kw, message):
    with pytest.raises(ConfigError, match=message):
        GRPOConfig(**kw)


@pytest.mark.parametrize("files, flags, message", [
    ({"bad.jsonl": (json.dumps({"prompt": [{"role": "user"}], "answer": "1"}) + "\n") * 4}, ["--dataset_name", "{bad}"],
     "message 0 has no 'content'"),
    ({}, ["--use_vllm", "true"], "use_vllm: a TRL GRPOConfig option that grpo-lm does not take (vLLM is a CUDA"),
    ({"trl.yaml": "use_vllm: true\n"}, ["--config", "{trl}"], "use_vllm: a TRL GRPOConfig option that grpo-lm does not take (vLLM is a CUDA"),
    ({}, ["--lr_scheduler_type", "polynomial"], "lr_scheduler_type: 'polynomial' is a TRL variant that grpo-lm does not implement"),
    ({}, ["--reward_funcs", "no_such_reward"], "reward_funcs: unknown reward function 'no_such_reward'"),
    ({}, ["--generation_kwargs", '{{"num_return_sequences": 2}}'], "generation_kwargs: num_return_sequences=2 is not taken here"),
])
def test_cli_refuses_bad_input_with_one_line(tmp_path, tiny_model_dir, files, flags, message):
    """The console script, as users launch it, with the default device: exit 2, one line, no run directory."""
    paths = {Path(name).stem: str(write(tmp_path / name, text)) for name, text in files.items()}
    cli = Path(sys.executable).with_name("grpo-lm")
    done = subprocess.run([str(cli), "train", "--model_name_or_path", str(tiny_model_dir), "--output_dir", str(tmp_path / "run"),
                           "--max_steps", "1", *[f.format(**paths) for f in flags]], capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "run").exists()


def test_cli_takes_a_trl_option_at_trls_default():
    """With TRL's default value the option changes nothing, so it is accepted (here: until the missing data stops the run)."""
    cli = Path(sys.executable).with_name("grpo-lm")
    done = subprocess.run([str(cli), "train", "--use_vllm", "false", "--dataset_name", "none.jsonl"], capture_output=True, text=True)
    assert done.returncode == 2 and "use_vllm" not in done.stderr and "none.jsonl" in done.stderr, done.stderr


def test_cli_refuses_conversations_for_a_model_without_a_chat_template(tmp_path, tiny_model_dir):
    """The console script, as users launch it: exit 2, one line naming the model and the fix, no run directory."""
    model = tmp_path / "no_template"
    model.mkdir()
    for f in Path(tiny_model_dir).iterdir():
        (model / f.name).write_bytes(f.read_bytes())
    config = json.loads((model / "tokenizer_config.json").read_text())
    config.pop("chat_template", None)
    (model / "tokenizer_config.json").write_text(json.dumps(config))
    (model / "chat_template.jinja").unlink(missing_ok=True)
    data = write(tmp_path / "chat.jsonl", "".join(json.dumps(r) + "\n" for r in chat_rows(8)))
    cli = Path(sys.executable).with_name("grpo-lm")
    done = subprocess.run([str(cli), "train", "--model_name_or_path", str(model), "--dataset_name", str(data), "--output_dir",
                           str(tmp_path / "run"), "--max_steps", "1"], capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert "has no chat template" in last and str(model) in last
    assert not (tmp_path / "run").exists()


def test_readme_shows_the_trl_style_example_as_it_is():
    """The README's Python API example is scripts/trl_style_example.py, character for character (that file is the one run)."""
    root = Path(__file__).resolve().parents[1]
    example = (root / "scripts" / "trl_style_example.py").read_text()
    assert f"```python\n{example}```" in (root / "README.md").read_text()


@pytest.mark.parametrize("fast", [True, False])
def test_bf16_is_mixed_precision_with_float32_weights(tmp_path, tiny_model_dir, fast):
    """TRL's bf16: the forwards run under bfloat16 autocast (log-probs move by bf16 rounding) while the weights stay float32."""
    import torch

    from grpo_lm.lm.logprobs import token_logprobs

    rows = [{"prompt": f"{i}+1=", "answer": str(i + 1)} for i in range(40)]
    trainer = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=completion_length, args=trl_config(tmp_path / "run", bf16=True, fast_decoder=fast),
                          train_dataset=Dataset.from_list(rows), log=lambda *_: None)
    rollout, _ = trainer.sampler.sample_groups(rows[:2], step=0)
    with torch.no_grad():
        mixed, _ = trainer.updater.logprobs(trainer.model, rollout, slice(None))
        full, _ = token_logprobs(trainer.model, rollout.prompt_ids, rollout.prompt_mask, rollout.completion_ids, rollout.completion_mask,
                                 group_size=4, fast=fast)
    assert all(p.dtype == torch.float32 for p in trainer.model.parameters())
    assert not torch.equal(mixed, full) and torch.allclose(mixed, full, atol=0.1)
    assert trainer.train()["steps"] == 3


def test_trl_habits_that_change_nothing_here_are_taken():
    """model_init_kwargs' dtype and trust_remote_code set our fields; TRL's usual gradient_checkpointing_kwargs is what we do anyway."""
    import torch

    cfg = GRPOConfig(model_init_kwargs={"torch_dtype": torch.bfloat16, "trust_remote_code": True},
                     gradient_checkpointing=True, gradient_checkpointing_kwargs={"use_reentrant": False})
    assert (cfg.dtype, cfg.trust_remote_code, cfg.model_init_kwargs) == ("bfloat16", True, {})
    with pytest.raises(ConfigError, match="model_init_kwargs: 'attn_implementation' not taken here"):
        GRPOConfig(model_init_kwargs={"attn_implementation": "sdpa"})
    with pytest.raises(ConfigError, match="gradient_checkpointing_kwargs: a TRL GRPOConfig option"):
        GRPOConfig(gradient_checkpointing_kwargs={"use_reentrant": True})


def test_eval_and_generate_render_conversations_as_training_does(tmp_path, tiny_model_dir):
    """grpo-lm eval and generate on the conversational task: the prompt the model sees is the chat template's text."""
    cli = str(Path(sys.executable).with_name("grpo-lm"))
    model = ["--model_name_or_path", str(tiny_model_dir), "--task", "addition_chat"]
    shown = subprocess.run([cli, "generate", *model, "--num_prompts", "2"], capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(shown) == 2 and all(line.startswith("<|user|>What is ") and "?<|assistant|>" in line for line in shown)
    scores = json.loads(subprocess.run([cli, "eval", *model, "--num_eval_prompts", "3"], capture_output=True, text=True, check=True).stdout)
    assert scores["num_prompts"] == 3 and 0 <= scores["accuracy"] <= 1 and "reward_mean" in scores


def test_the_final_line_and_summary_report_each_reward_and_completions_show_the_last_step(tmp_path, tiny_chat_model_dir):
    """What was optimised is reported: each reward function's held-out mean before and after, in the final line and summary.json;
    completions.jsonl has the last step, and its rows span several prompts' groups."""
    lines: list[str] = []
    out = tmp_path / "run"
    summary = GRPOTrainer(model=str(tiny_chat_model_dir), reward_funcs=[completion_length, has_digit],
                          args=trl_config(out, max_steps=3, num_completions_to_log=4, log_completions_steps=100),
                          train_dataset=Dataset.from_list(chat_rows(24)), log=lambda *a: lines.append(" ".join(map(str, a)))).train()
    for key in ("rewards/completion_length/mean", "rewards/has_digit/mean"):
        assert summary["initial_eval"][key] is not None and summary["final_eval"][key] is not None
    final = lines[-1]
    assert re.search(r"rewards completion_length \d\.\d{3} -> \d\.\d{3}, has_digit \d\.\d{3} -> \d\.\d{3};", final), final
    acc = summary["final_eval"]["accuracy"]
    assert f"SE {(acc * (1 - acc) / 3) ** 0.5:.3f}, 3 prompts" in final  # fewer than 100 prompts: the binomial standard error
    logged = [json.loads(line) for line in (out / "completions.jsonl").read_text().splitlines()]
    assert sorted({r["step"] for r in logged}) == [1, 3]
    assert len({json.dumps(r["prompt"]) for r in logged if r["step"] == 3}) == 2  # 4 rows: 2 of each of 2 groups
    assert {"rewards/has_digit", "rewards/completion_length", "advantage", "correct"} <= set(logged[0])


def test_min_new_tokens_fixes_the_completion_length(tmp_path, tiny_model_dir):
    """TRL's generation_kwargs={"min_new_tokens": N} sets min_completion_length; at max_completion_length every completion has that
    length (EOS is forbidden until then), in training and in evaluation."""
    with pytest.raises(ConfigError, match="generation_kwargs: max_new_tokens=4 is not taken here"):
        GRPOConfig(generation_kwargs={"max_new_tokens": 4})
    with pytest.raises(ConfigError, match="min_completion_length: 9 is more than max_completion_length"):
        GRPOConfig(min_completion_length=9, max_completion_length=8)
    cfg = trl_config(tmp_path / "run", generation_kwargs={"min_new_tokens": 6})
    assert (cfg.min_completion_length, cfg.generation_kwargs) == (6, {})
    rows = [{"prompt": f"{i}+1=", "answer": str(i + 1)} for i in range(40)]
    GRPOTrainer(model=str(tiny_model_dir), reward_funcs=completion_length, args=cfg, train_dataset=Dataset.from_list(rows),
                log=lambda *_: None).train()
    metrics = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["completions/min_length"] == r["completions/max_length"] == 6 for r in metrics)


def test_the_log_says_when_generation_kwargs_send_sampling_to_generate(tmp_path, tiny_model_dir):
    """A generate keyword that fast_decoder does not apply sends sampling alone to generate; repetition_penalty and min_p do not."""
    rows = Dataset.from_list([{"prompt": f"{i}+1=", "answer": str(i + 1)} for i in range(16)])
    for kwargs, line in [({"no_repeat_ngram_size": 2}, "sampling: the model's generate (generation_kwargs no_repeat_ngram_size = 2, "
                                                       "which only generate() applies)"),
                         ({"repetition_penalty": 1.2, "min_p": 0.1}, None)]:
        lines: list[str] = []
        trainer = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=completion_length, train_dataset=rows,
                              args=trl_config(tmp_path / str(len(kwargs)), max_steps=1, generation_kwargs=kwargs),
                              log=lambda *a, lines=lines: lines.append(" ".join(map(str, a))))
        assert "forward: grpo_lm fast_decoder" in lines and trainer.updater.fast
        assert trainer.sampler.fast == (line is None) and (line in lines if line else not any(x.startswith("sampling:") for x in lines))


def test_held_out_prompts_that_are_also_train_prompts_are_counted_in_a_warning(tmp_path, tiny_model_dir):
    lines: list[str] = []
    rows = [{"prompt": f"q{i % 5}:", "answer": "7"} for i in range(40)]  # 5 prompts, each 8 times: any split overlaps
    GRPOTrainer(model=str(tiny_model_dir), reward_funcs=completion_length, args=trl_config(tmp_path / "run", max_steps=1),
                train_dataset=Dataset.from_list(rows), log=lambda *a: lines.append(" ".join(map(str, a))))
    assert any(re.match(r"warning: [1-4] of the 4 held-out prompts also appear in the train split", line) for line in lines), lines


def test_a_run_without_evaluation_trains_on_all_its_data_as_trl(tmp_path, tiny_model_dir):
    rows = Dataset.from_list([{"prompt": f"{i}+1=", "answer": str(i + 1)} for i in range(40)])
    quiet = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=completion_length, args=trl_config(tmp_path / "a", num_eval_prompts=None),
                        train_dataset=rows,
                        log=lambda *_: None)
    assert (len(quiet.data["train"]), len(quiet.data["test"])) == (40, 0)
    held = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=completion_length, train_dataset=rows, log=lambda *_: None,
                       args=trl_config(tmp_path / "b", eval_strategy="steps", eval_steps=2))
    assert (len(held.data["train"]), len(held.data["test"])) == (36, 4)  # eval_fraction 0.1 held out for evaluation
    assert quiet.train()["final_eval"] is None
