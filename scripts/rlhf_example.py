"""Offline RLHF on the built-in tiny model: a reward model learnt from preference pairs, then GRPO against it alone.

    .venv/bin/python scripts/rlhf_example.py [--task reversal|addition|addition_chat] [--rm_steps 300] [--max_steps 300]

1. Preferences in TRL's RewardTrainer format (``prompt`` / ``chosen`` / ``rejected``; plain text, or messages for
   ``addition_chat``) for a built-in task: ``chosen`` is the answer, ``rejected`` a near miss (reversal: two neighbouring
   letters swapped, one dropped or one doubled; addition: off by 1, 2, 10 or 11, or its digits reversed). Train pairs come
   from the task's train prompts, held-out pairs from its held-out prompts (the tasks keep each word or pair on one side).
2. The reward model: a ``LlamaForSequenceClassification`` (num_labels=1) initialised from the warm-started built-in policy, as
   InstructGPT's reward model starts from the SFT model (``--init scratch``: random weights of the same shape), trained with
   the Bradley-Terry loss -logsigmoid(r_chosen - r_rejected) on exactly the text grpo-lm's scorer reads.
3. Its held-out preference accuracy (r_chosen > r_rejected), and how it ranks the policy's own greedy answers (correct above
   wrong: the AUC), before and after GRPO.
4. Saved with its tokenizer, then GRPO on the built-in tiny model with ``reward_funcs=<that directory>``, and no other reward.
5. The policy's held-out mean reward-model score and exact-match accuracy (the true task metric), before and after.

Measured (2 CPU cores, seed 0, reversal, about 2 minutes when the cores are free): held-out preference accuracy 0.86, yet
GRPO against this reward model alone raises its score and drives exact-match accuracy to about 0: the policy finds answers
the model scores above any true reversal (reward hacking), with beta 0.1 too. results.md has the figures of a run.

Writes preferences_{train,heldout}.jsonl, reward_model/, grpo/ (the run), results.json, results.md and rlhf_example.png
under --out, and prints the table.
"""

from __future__ import annotations

import json
import random
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from transformers import AutoModelForSequenceClassification, PreTrainedTokenizerBase

from grpo_lm import GRPOConfig, GRPOTrainer
from grpo_lm.lm.chat import reward_completions
from grpo_lm.lm.generation import sample
from grpo_lm.lm.models import load_model_and_tokenizer
from grpo_lm.lm.preparation import load_data, prepare_model
from grpo_lm.lm.reward_models import RewardModel, RewardModelOptions, reward_set
from grpo_lm.lm.tasks import is_correct
from grpo_lm.outputs import moving_average, read_jsonl


@dataclass
class RLHFArgs:
    """Options of scripts/rlhf_example.py."""

    task: Literal["reversal", "addition", "addition_chat"] = "reversal"
    """The built-in task. Its reward model must check answers: a reversal is checked by matching letters, which the tiny model
    learns (held-out preference accuracy about 0.85), a sum by adding, which it hardly does (about 0.55). addition_chat's
    prompts and preferences are conversations, rendered by the chat template."""
    init: Literal["policy", "scratch"] = "policy"
    """The reward model's starting weights: the warm-started built-in policy's (its score head new), or random."""
    train_pairs: int = 4000
    """Preference pairs drawn from the task's train prompts."""
    heldout_pairs: int = 500
    """Preference pairs drawn from the task's held-out prompts, to measure the reward model."""
    rm_steps: int = 300
    """Reward-model optimizer steps (AdamW, Bradley-Terry loss)."""
    rm_batch_size: int = 64
    """Preference pairs per reward-model step."""
    rm_learning_rate: float = 3e-4
    """The reward model's AdamW learning rate (constant)."""
    max_steps: int = 300
    """GRPO generation steps (the built-in preset's other options: 16 prompts x 8 completions a step, learning rate 1e-4)."""
    beta: float = 0.0
    """GRPO's KL weight to the starting policy (the preset's 0: nothing holds the policy near the answers it knew)."""
    eval_steps: int = 100
    """Held-out greedy evaluation interval of the GRPO run (also before the first step and after the last)."""
    seed: int = 0
    """Seed of the preference data, the reward model's training and the GRPO run."""
    threads: int = 2
    """torch.set_num_threads."""
    out: str = "runs/rlhf-example"
    """Where the data, the reward model, the GRPO run and the results go."""


def near_miss(answer: str, task: str, rng: random.Random) -> str:
    """A wrong answer close to ``answer``, as the policy's mistakes are. A sum: off by 1, 2, 10 or 11, or its digits reversed.
    A reversed word: two neighbouring letters swapped, one dropped or one doubled."""
    if task.startswith("addition"):
        s = int(answer)
        options = {s + d for d in (-11, -10, -2, -1, 1, 2, 10, 11)} | {int(answer[::-1])}
        return str(rng.choice(sorted(o for o in options if o >= 0 and o != s)))
    letters, i = list(answer), rng.randrange(len(answer) - 1)
    edit = rng.randrange(3)
    if edit == 0:
        letters[i], letters[i + 1] = letters[i + 1], letters[i]
    elif edit == 1:
        del letters[i]
    else:
        letters.insert(i, letters[i])
    wrong = "".join(letters)
    return wrong if wrong != answer else answer + answer[-1]  # a swap of two equal letters changes nothing


def preferences(rows: list[dict[str, Any]], n: int, task: str, rng: random.Random) -> list[dict[str, Any]]:
    """``n`` pairs in TRL's explicit-prompt preference format: a prompt, the chosen completion and the rejected one (each an
    assistant message where the prompt is a conversation)."""
    pairs = []
    conversational = task.endswith("_chat")
    for row in rng.sample(rows, min(n, len(rows))):
        chosen, rejected = row["answer"], near_miss(row["answer"], task, rng)
        if conversational:
            chosen, rejected = [{"role": "assistant", "content": chosen}], [{"role": "assistant", "content": rejected}]
        pairs.append({"prompt": row["prompt"], "chosen": chosen, "rejected": rejected})
    return pairs


def write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def pair_scores(rm: RewardModel, pairs: list[dict[str, Any]]) -> tuple[torch.Tensor, torch.Tensor]:
    """r(chosen) and r(rejected) [P] each, through the scorer GRPO uses, with gradients when the model is in training."""
    prompts = [p["prompt"] for p in pairs] * 2
    texts = rm.texts(prompts, [p["chosen"] for p in pairs] + [p["rejected"] for p in pairs])
    batch = rm.tokenizer(text=texts, return_tensors="pt", padding=True, padding_side="right", add_special_tokens=False)
    r = rm.model(**batch).logits[:, 0]
    return r[: len(pairs)], r[len(pairs):]


def preference_accuracy(rm: RewardModel, pairs: list[dict[str, Any]]) -> float:
    with torch.no_grad():
        chosen, rejected = pair_scores(rm, pairs)
    return float((chosen > rejected).float().mean())


def train_reward_model(args: RLHFArgs, policy_path: str, tokenizer: PreTrainedTokenizerBase, train: list[dict[str, Any]],
                       heldout: list[dict[str, Any]]) -> tuple[RewardModel, list[dict[str, float]]]:
    """The Bradley-Terry fit; returns the model and its curve (loss every step, held-out accuracy every 50)."""
    torch.manual_seed(args.seed)
    model = AutoModelForSequenceClassification.from_pretrained(policy_path, num_labels=1)  # the backbone, and a new score head
    if args.init == "scratch":
        model = type(model)(model.config)
    model.config.pad_token_id = tokenizer.pad_token_id  # it scores the last token that is not padding
    rm = RewardModel(model, tokenizer, "reward_model", RewardModelOptions())
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.rm_learning_rate)
    rng = random.Random(args.seed)
    curve: list[dict[str, float]] = []
    for step in range(1, args.rm_steps + 1):
        model.train()
        chosen, rejected = pair_scores(rm, rng.sample(train, args.rm_batch_size))
        loss = -F.logsigmoid(chosen - rejected).mean()  # Bradley-Terry: P(chosen preferred) = sigmoid(r_c - r_r)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        point = {"step": step, "loss": loss.item()}
        if step % 50 == 0 or step == args.rm_steps:
            model.eval()
            point["heldout_accuracy"] = preference_accuracy(rm, heldout)
            print(f"  reward model step {step}: loss {loss.item():.3f}, held-out preference accuracy {point['heldout_accuracy']:.3f}",
                  flush=True)
        curve.append(point)
    model.eval()
    return rm, curve


def judge_policy(rm: RewardModel, model_path: str, rows: list[dict[str, Any]]) -> dict[str, float]:
    """The policy's greedy answers to ``rows``: exact-match accuracy, mean reward-model score, and the AUC with which the reward
    model ranks its correct answers above its wrong ones (the chance that a random correct one outscores a random wrong one)."""
    model, tokenizer = load_model_and_tokenizer(model_path)
    prompts = [r["prompt"] for r in rows]
    with torch.no_grad():
        texts = sample(model, tokenizer, prompts, max_completion_length=8, greedy=True).texts
    scores = rm(prompts=prompts, completions=reward_completions(prompts, texts))
    correct = [is_correct(t, r["answer"]) for t, r in zip(texts, rows)]
    good = [s for s, c in zip(scores, correct) if c]
    bad = [s for s, c in zip(scores, correct) if not c]
    auc = sum((g > b) + 0.5 * (g == b) for g in good for b in bad) / (len(good) * len(bad)) if good and bad else float("nan")
    return {"accuracy": sum(correct) / len(rows), "rm_score": sum(scores) / len(scores), "rm_auc": auc}


def plot(curve: list[dict[str, float]], run_dir: Path, name: str, initial: dict[str, float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_jsonl(run_dir / "metrics.jsonl")
    fig, (ax_rm, ax_batch, ax_eval) = plt.subplots(1, 3, figsize=(13, 3.8))
    ax_rm.plot([p["step"] for p in curve], moving_average([p["loss"] for p in curve]), label="Bradley-Terry loss (smoothed)")
    evals = [(p["step"], p["heldout_accuracy"]) for p in curve if "heldout_accuracy" in p]
    ax_rm.plot(*zip(*evals), marker="o", ms=3, label="held-out preference accuracy")
    ax_rm.set_title("reward model training")
    ax_rm.set_xlabel("reward-model step")
    batch = [(r["step"], r[f"rewards/{name}/mean"]) for r in rows if r.get(f"rewards/{name}/mean") is not None]
    ax_batch.plot([b[0] for b in batch], moving_average([b[1] for b in batch]), label="batch reward-model score (smoothed)")
    ax_batch.set_title("GRPO: the reward it optimises")
    ax_batch.set_xlabel("GRPO step")
    points = [(0, initial["accuracy"], initial[f"rewards/{name}/mean"])]  # before the first step
    points += [(r["step"], r["eval/accuracy"], r[f"eval/rewards/{name}/mean"]) for r in rows if "eval/accuracy" in r]
    ax_eval.plot([p[0] for p in points], [p[1] for p in points], marker="o", ms=3, color="tab:green", label="held-out accuracy (true)")
    ax_eval.set_xlabel("GRPO step")
    ax_eval.set_ylabel("exact-match accuracy")
    twin = ax_eval.twinx()
    twin.plot([p[0] for p in points], [p[2] for p in points], marker="s", ms=3, color="tab:purple", label="held-out reward-model score")
    twin.set_ylabel("mean reward-model score")
    ax_eval.set_title("held-out, greedy")
    for ax in (ax_rm, ax_batch, ax_eval, twin):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right" if ax is not twin else "center right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    from grpo_lm.argparsing import parse_args
    from grpo_lm.errors import ConfigError

    try:
        args = parse_args(RLHFArgs, argv, "rlhf_example.py", __doc__.split("\n\n")[0])
    except ConfigError as exc:
        print(f"rlhf_example.py: error: {exc}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    # The built-in policy, warm-started as the GRPO run will find it (the same options, so the run reuses the cached model).
    task = args.task
    cfg = GRPOConfig(task=task)
    cfg.apply_presets()
    data, data_key = load_data(cfg)
    _, tokenizer, policy_path = prepare_model(cfg, data, data_key, log=print)
    rng = random.Random(args.seed)
    train = preferences(data["train"].to_list(), args.train_pairs, task, rng)
    heldout = preferences(data["test"].to_list(), args.heldout_pairs, task, rng)
    write_jsonl(out / "preferences_train.jsonl", train)
    write_jsonl(out / "preferences_heldout.jsonl", heldout)
    print(f"{len(train)} train and {len(heldout)} held-out preference pairs, e.g. {json.dumps(train[0])}", flush=True)

    t0 = time.perf_counter()
    rm, curve = train_reward_model(args, policy_path, tokenizer, train, heldout)
    rm_seconds = time.perf_counter() - t0
    rm_dir = out / "reward_model"
    rm.model.save_pretrained(rm_dir)
    tokenizer.save_pretrained(rm_dir)
    loaded = reward_set([str(rm_dir)]).funcs[0]  # as the GRPO run loads it
    assert isinstance(loaded, RewardModel)
    pref_accuracy = preference_accuracy(loaded, heldout)
    eval_rows = data["test"].select(range(500)).to_list()
    before = judge_policy(loaded, policy_path, eval_rows)
    print(f"reward model: held-out preference accuracy {pref_accuracy:.3f} after {args.rm_steps} steps ({rm_seconds:.0f} s); on the "
          f"policy's own greedy answers its AUC is {before['rm_auc']:.3f}", flush=True)

    grpo_args = GRPOConfig(task=task, output_dir=str(out / "grpo"), overwrite=True, seed=args.seed, max_steps=args.max_steps,
                           eval_steps=args.eval_steps, save_steps=0, report_to="none", beta=args.beta)
    summary = GRPOTrainer(model="builtin:tiny", reward_funcs=str(rm_dir), args=grpo_args).train()
    after = judge_policy(loaded, str(out / "grpo" / "final"), eval_rows)
    name = loaded.__name__
    initial, final = summary["initial_eval"], summary["final_eval"]
    results = {
        "args": asdict(args), "reward_model": {"heldout_preference_accuracy": pref_accuracy, "train_seconds": round(rm_seconds, 1),
                                               "auc_on_policy_before": before["rm_auc"], "auc_on_policy_after": after["rm_auc"]},
        "heldout_rm_score": [initial[f"rewards/{name}/mean"], final[f"rewards/{name}/mean"]],
        "heldout_accuracy": [initial["accuracy"], final["accuracy"]], "grpo_wall_seconds": summary["wall_seconds"],
        "num_eval_prompts": summary["num_eval_prompts"], "wall_seconds": round(time.perf_counter() - start, 1),
    }
    table = [
        f"RLHF on the built-in tiny model ({task}, seed {args.seed}, reward model from the {args.init}, {args.max_steps} GRPO steps, "
        f"beta {args.beta:g})",
        "",
        "| | before GRPO | after GRPO |",
        "|---|---|---|",
        f"| held-out mean reward-model score ({summary['num_eval_prompts']} prompts, greedy) | {initial[f'rewards/{name}/mean']:.3f} | "
        f"{final[f'rewards/{name}/mean']:.3f} |",
        f"| held-out exact-match accuracy (the true metric) | {initial['accuracy']:.3f} | {final['accuracy']:.3f} |",
        f"| reward model's AUC on the policy's greedy answers (correct above wrong) | {before['rm_auc']:.3f} | {after['rm_auc']:.3f} |",
        "",
        f"Reward model: held-out preference accuracy {pref_accuracy:.3f} on {len(heldout)} pairs ({args.rm_steps} steps, "
        f"{rm_seconds:.0f} s). Whole script: {results['wall_seconds']:.0f} s.",
    ]
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text("\n".join(table) + "\n")
    plot(curve, out / "grpo", name, initial, out / "rlhf_example.png")
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
