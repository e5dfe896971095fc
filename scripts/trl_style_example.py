"""A TRL-style script run by grpo-lm: conversational data, a conversational reward, TRL's option names (offline)."""

from datasets import Dataset

from grpo_lm import GRPOConfig, GRPOTrainer

# As in TRL, each prompt is a list of messages; the tokenizer's chat template renders it.
train_dataset = Dataset.from_list([
    {"prompt": [{"role": "user", "content": f"What is {a}+{b}?"}], "answer": str(a + b)}
    for a in range(100) for b in range(100)
])


def correct(completions, answer, **kwargs):
    """TRL's conversational reward contract: each completion is [{"role": "assistant", "content": text}]."""
    return [1.0 if c[0]["content"].strip() == a else 0.0 for c, a in zip(completions, answer)]


args = GRPOConfig(
    output_dir="runs/trl-style-example",
    per_device_train_batch_size=128,  # completions per process: 16 prompts x 8 generations
    num_generations=8,
    max_completion_length=8,
    max_steps=300,
    # TRL's defaults suit a large pretrained model; the 1M-parameter built-in one trains with the built-in tasks' values.
    learning_rate=1e-4,
    lr_scheduler_type="constant_with_warmup",
    warmup_steps=10,
    loss_type="grpo",
    seed=0,
    eval_strategy="steps",  # greedy held-out scores every eval_steps steps, and before the first and after the last
    eval_steps=100,
    logging_steps=10,
    report_to="none",
    use_cpu=True,
    bf16=False,
    overwrite=True,
)
trainer = GRPOTrainer(model="builtin:tiny", reward_funcs=[correct], args=args, train_dataset=train_dataset)
summary = trainer.train()
print(summary["initial_eval"], "->", summary["final_eval"])
