"""LoRA through peft: only the adapter trains and is checkpointed, the reference is the base model, resume is exact, final/ merges."""

import json

import pytest
import torch
from peft import PeftModel
from support import OLD_DEFAULTS, crash_at_step_3_then_resume, quiet
from transformers import AutoModelForCausalLM

from grpo_lm.checkpoints import list_checkpoints
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm.logprobs import token_logprobs
from grpo_lm.lm.trainer import GRPOTrainer

LLAMA_LINEAR = ["down_proj", "gate_proj", "k_proj", "o_proj", "q_proj", "up_proj", "v_proj"]

def lora_config(model_dir, data, out, **overrides):
    """A LoRA run whose rewards differ within every group (completion length), so each update moves the adapter."""
    base = {**OLD_DEFAULTS, **dict(model_name_or_path=str(model_dir), dataset_name=str(data), output_dir=str(out), reward_funcs=["length_penalty"],
                reward_kwargs={"length_penalty": {"target": 2}}, num_generations=4, prompts_per_step=4, max_completion_length=4,
                max_steps=4, num_eval_prompts=4, eval_strategy="steps", eval_steps=2, save_steps=2, log_completions_steps=0, learning_rate=1e-2,
                warmup_steps=0, seed=0, use_peft=True, lora_r=4, lora_alpha=8, beta=0.04)}
    base.update(overrides)
    return GRPOConfig(**base)


@pytest.fixture(scope="module")
def adapter_run(tiny_model_dir, sevens_jsonl, tmp_path_factory):
    """Four LoRA steps with a KL term, final/ left as the adapter alone; the trainer is kept for inspection."""
    out = tmp_path_factory.mktemp("lora") / "adapter"
    trainer = GRPOTrainer(args=lora_config(tiny_model_dir, sevens_jsonl, out, merge_adapter_on_save=False), log=quiet)
    trainer.train()
    return trainer, out


def lora_targets(model):
    return sorted({name.split(".")[-4] for name, p in model.named_parameters() if p.requires_grad})


def test_base_weights_frozen_and_adapter_trained(adapter_run, tiny_model_dir):
    trainer, _ = adapter_run
    model = trainer.accelerator.unwrap_model(trainer.model)
    original = AutoModelForCausalLM.from_pretrained(tiny_model_dir).state_dict()
    frozen = {n: p for n, p in model.named_parameters() if not p.requires_grad}
    assert len(frozen) == len(dict(AutoModelForCausalLM.from_pretrained(tiny_model_dir).named_parameters()))
    for name, p in frozen.items():
        assert torch.equal(p, original[name.removeprefix("base_model.model.").replace(".base_layer", "")]), name
    lora_b = [p for n, p in model.named_parameters() if "lora_B" in n]
    assert lora_targets(model) == LLAMA_LINEAR  # all-linear on a Llama: every projection, not the tied output head
    assert lora_b and all(p.abs().max() > 0 for p in lora_b)  # peft starts B at 0; training moved every one
    assert trainer.updater.ref_model is None  # beta > 0, yet no second copy of the model


def test_reference_log_probs_are_the_base_models(adapter_run, tiny_model_dir):
    trainer, _ = adapter_run
    rollout, _ = trainer.generate_and_score()
    ref = trainer.updater.reference_logprobs(rollout, [slice(0, 7), slice(7, None)])
    base = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    args = (rollout.prompt_ids, rollout.prompt_mask, rollout.completion_ids, rollout.completion_mask)
    with torch.no_grad():
        expected, _ = token_logprobs(base, *args)
        policy, _ = token_logprobs(trainer.accelerator.unwrap_model(trainer.model).eval(), *args)
    torch.testing.assert_close(ref, expected, atol=1e-6, rtol=0)
    assert (policy - expected).abs().max() > 1e-3  # the adapter is on outside the reference pass
    rows = [json.loads(line) for line in (trainer.output_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["kl"] > 0


def test_checkpoints_hold_only_the_adapter(adapter_run):
    _, out = adapter_run
    checkpoints = list_checkpoints(out)
    assert [c.name for c in checkpoints] == ["checkpoint-2", "checkpoint-4"]
    for checkpoint in checkpoints:  # the last one too, written before final/ (which may merge the adapter in place)
        files = {p.name for p in (checkpoint / "model").iterdir()}
        assert {"adapter_config.json", "adapter_model.safetensors", "tokenizer.json"} <= files
        assert not files & {"model.safetensors", "config.json"}
        assert (checkpoint / "model" / "adapter_model.safetensors").stat().st_size < 300_000  # 47k float32 weights, not the model's 1.1M
    assert not (out / "final" / "model.safetensors").exists()  # merge_adapter_on_save: false


def test_merged_final_loads_plainly_and_matches_the_adapter(adapter_run, tiny_model_dir, sevens_jsonl, tmp_path):
    trainer, adapter_out = adapter_run
    # The same seeded run again, with the merge on: the same adapter, folded into the weights.
    GRPOTrainer(args=lora_config(tiny_model_dir, sevens_jsonl, tmp_path / "merged"), log=quiet).train()
    assert not (tmp_path / "merged" / "final" / "adapter_config.json").exists()
    merged = AutoModelForCausalLM.from_pretrained(tmp_path / "merged" / "final")
    adapter = PeftModel.from_pretrained(AutoModelForCausalLM.from_pretrained(tiny_model_dir), adapter_out / "final").eval()
    rollout, _ = trainer.generate_and_score()
    args = (rollout.prompt_ids, rollout.prompt_mask, rollout.completion_ids, rollout.completion_mask)
    with torch.no_grad():
        torch.testing.assert_close(token_logprobs(merged, *args)[0], token_logprobs(adapter, *args)[0], atol=1e-5, rtol=0)


def test_killed_lora_run_resumes_to_the_same_result(tiny_model_dir, sevens_jsonl, tmp_path):
    # Dropout and mu = 2: the RNG and optimizer state matter. Three rounds of two steps; the third, sampled at step 4, dies.
    kw = dict(max_steps=6, lora_dropout=0.1, beta=0.0, num_iterations=2)
    GRPOTrainer(args=lora_config(tiny_model_dir, sevens_jsonl, tmp_path / "ref", **kw), log=quiet).train()
    out = tmp_path / "resumed"
    crash_at_step_3_then_resume(lora_config(tiny_model_dir, sevens_jsonl, out, reward_funcs=["length_penalty", "test_crash_at_step_3"],
                                            reward_weights=[1.0, 0.0], **kw))
    a = [json.loads(line) for line in (tmp_path / "ref" / "metrics.jsonl").read_text().splitlines()]
    b = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b):
        for key in ("reward", "loss", "entropy", "approx_kl", "grad_norm"):
            assert (key in ra) == (key in rb), (ra["step"], key)  # a round's reward is in its first step's row
            assert ra.get(key, 0.0) == pytest.approx(rb.get(key, 0.0), rel=1e-5, abs=1e-6), (ra["step"], key)
    wa = AutoModelForCausalLM.from_pretrained(tmp_path / "ref" / "final").state_dict()
    wb = AutoModelForCausalLM.from_pretrained(out / "final").state_dict()
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_builtin_tiny_trains_with_lora(tmp_path, monkeypatch):
    # A cache of its own: test_trainer checks that the first use of builtin:tiny builds it.
    monkeypatch.setenv("GRPO_LM_CACHE", str(tmp_path / "cache"))
    cfg = GRPOConfig(task="addition", warmstart_max_steps=10, output_dir=str(tmp_path / "run"), use_peft=True, max_steps=2,
                     prompts_per_step=4, num_generations=4, num_eval_prompts=8, eval_strategy="no", save_steps=0, log_completions_steps=0)
    trainer = GRPOTrainer(args=cfg, log=quiet)
    assert lora_targets(trainer.model) == LLAMA_LINEAR
    trainer.train()
    AutoModelForCausalLM.from_pretrained(tmp_path / "run" / "final")


@pytest.mark.parametrize("overrides, message", [
    (dict(use_peft=True, lora_r=0), "lora_r: must be >= 1"),
    (dict(use_peft=True, lora_alpha=0), "lora_alpha: must be > 0"),
    (dict(use_peft=True, lora_dropout=1.0), r"lora_dropout: must be in \[0, 1\)"),
    (dict(lora_r=8), "lora_r: applies only to a LoRA run; also set use_peft: true"),
    (dict(lora_target_modules=["q_proj"]), "lora_target_modules: applies only to a LoRA run"),
    (dict(merge_adapter_on_save=False), "merge_adapter_on_save: applies only to a LoRA run"),
    (dict(logprob_chunk_size=-1), "logprob_chunk_size: must be >= 0"),
])
def test_lora_and_memory_options_are_validated(overrides, message):
    with pytest.raises(ConfigError, match=message):
        GRPOConfig(**overrides)


def test_unknown_target_module_is_one_line(tiny_model_dir, sevens_jsonl, tmp_path):
    with pytest.raises(ConfigError, match="lora_target_modules: .*; name linear layers of the model"):
        GRPOTrainer(args=lora_config(tiny_model_dir, sevens_jsonl, tmp_path / "run", lora_target_modules=["no_such_proj"]), log=quiet)
