"""The built-in offline model: a 1M-parameter Llama with a character-level tokenizer.

There is no model hub on an offline machine, so ``model_name_or_path: builtin:tiny`` builds its own
starting point: a ``LlamaForCausalLM`` from a config (4 layers, width 128) and a ``tokenizers``
word-level model over the 95 printable ASCII characters plus ``<pad>``, ``<eos>`` and ``<unk>``.
Both are saved with ``save_pretrained`` and load back through ``AutoModelForCausalLM`` and
``AutoTokenizer``, exactly like a hub checkpoint. The tokenizer has a chat template written in its own
characters (``<|user|>What is 2+2?<|assistant|>``), so conversational data runs on it as on a chat model.

A randomly initialised model never samples a correct answer, so GRPO would have no signal. The
model is therefore warm-started by supervised fine-tuning on the task's train split (loss on the
answer and EOS only), and the warm start *stops early*, as soon as greedy accuracy on a validation
slice of the train split reaches ``warmstart_target_accuracy``. The result knows the format and is
right some of the time, which leaves a real gap for RL to close. It is cached on disk, keyed by
everything that determines it, so later runs skip the warm start.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from datasets import Dataset
from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

from grpo_lm.lm.chat import render_prompts
from grpo_lm.lm.evaluation import evaluate

BUILTIN_TINY = "builtin:tiny"
ARCH_VERSION = 2  # bump when the architecture, the tokenizer or the warm-start recipe changes: it keys the cache (2: the chat template)
SPECIAL_TOKENS = ("<pad>", "<eos>", "<unk>")
CHAT_TEMPLATE = ("{% for message in messages %}<|{{ message['role'] }}|>{{ message['content'] }}"
                 "{% if message['role'] == 'assistant' %}{{ eos_token }}{% endif %}{% endfor %}"
                 "{% if add_generation_prompt %}<|assistant|>{% endif %}")
"""Each turn as <|role|>content (an assistant turn ends with EOS), then <|assistant|>: every character is in the vocabulary."""
WARMSTART = {"batch_size": 64, "eval_every": 10, "validation_rows": 200, "seed": 0}


def cache_root() -> Path:
    """Where built models are cached: ``$GRPO_LM_CACHE``, else ``~/.cache/grpo_lm``."""
    return Path(os.environ.get("GRPO_LM_CACHE", Path.home() / ".cache" / "grpo_lm"))


def build_tokenizer() -> PreTrainedTokenizerFast:
    """Character-level tokenizer: one token per printable ASCII character."""
    vocab = {tok: i for i, tok in enumerate([*SPECIAL_TOKENS, *(chr(c) for c in range(32, 127))])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")  # every character its own piece
    tok.decoder = decoders.Fuse()  # join characters back with no separator
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", unk_token="<unk>", padding_side="left", model_max_length=128,
    )
    tokenizer.chat_template = CHAT_TEMPLATE
    return tokenizer


def build_model(tokenizer: PreTrainedTokenizerFast, seed: int = 0) -> LlamaForCausalLM:
    """A freshly initialised 4-layer, width-128 Llama sized for the tokenizer."""
    config = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=128,
        intermediate_size=512,
        num_hidden_layers=4,
        num_attention_heads=4,
        num_key_value_heads=4,
        max_position_embeddings=128,
        tie_word_embeddings=True,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id,
        bos_token_id=None,
    )
    torch.manual_seed(seed)
    return LlamaForCausalLM(config)


def _sft_batch(tokenizer: PreTrainedTokenizerFast, rows: list[dict]) -> dict[str, torch.Tensor]:
    """Right-padded prompt+answer+EOS with labels only on answer and EOS ([B, L] each); conversations through the chat template.

    A row with a non-empty ``demonstration`` (an episode's turns: model, environment, model, ...) is that transcript instead,
    each model turn ending with EOS and labelled, the environment's turns not: the episode rollout's layout.
    """
    seqs, labels = [], []
    for r, prompt in zip(rows, render_prompts(tokenizer, [r["prompt"] for r in rows])):
        p = tokenizer(prompt, add_special_tokens=False)["input_ids"]
        seq, lab = list(p), [-100] * len(p)
        for k, segment in enumerate(r.get("demonstration") or [str(r["answer"])]):
            ids = tokenizer(segment, add_special_tokens=False)["input_ids"]
            model_turn = k % 2 == 0
            ids = ids + [tokenizer.eos_token_id] if model_turn else ids
            seq += ids
            lab += ids if model_turn else [-100] * len(ids)
        seqs.append(seq)
        labels.append(lab)
    width = max(map(len, seqs))
    ids = torch.full((len(rows), width), tokenizer.pad_token_id)
    lab = torch.full((len(rows), width), -100)
    att = torch.zeros((len(rows), width), dtype=torch.long)
    for i, (seq, lab_row) in enumerate(zip(seqs, labels)):
        ids[i, : len(seq)] = torch.tensor(seq)
        lab[i, : len(lab_row)] = torch.tensor(lab_row)
        att[i, : len(seq)] = 1
    return {"input_ids": ids, "attention_mask": att, "labels": lab}


def warm_start(
    model: LlamaForCausalLM,
    tokenizer: PreTrainedTokenizerFast,
    train: Dataset,
    *,
    target_accuracy: float,
    max_steps: int,
    max_completion_length: int,
    learning_rate: float,
    progress: Callable[[int, float], None] | None = None,
) -> dict[str, float]:
    """Supervised steps until validation greedy accuracy >= target_accuracy (or max_steps)."""
    rows = train.to_list()
    n_val = min(WARMSTART["validation_rows"], max(1, len(rows) // 10))
    val, fit = rows[-n_val:], rows[:-n_val] or rows
    # A demonstration's first model turn is what validation asks for: the warm start stops once the model has its format.
    val = [{**r, "answer": r["demonstration"][0]} if r.get("demonstration") else r for r in val]
    rng = random.Random(WARMSTART["seed"])
    opt = torch.optim.AdamW(model.parameters(), lr=learning_rate)
    accuracy, step = 0.0, 0
    model.train()
    while step < max_steps:
        batch = _sft_batch(tokenizer, rng.sample(fit, min(WARMSTART["batch_size"], len(fit))))
        loss = model(**batch).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % WARMSTART["eval_every"] == 0 or step == max_steps:
            accuracy = evaluate(model, tokenizer, val, max_completion_length=max_completion_length)["accuracy"]
            if progress is not None:
                progress(step, accuracy)
            if accuracy >= target_accuracy:
                break
    model.eval()
    return {"warmstart_steps": step, "warmstart_val_accuracy": accuracy}


def builtin_tiny(
    train: Dataset,
    data_key: str,
    *,
    target_accuracy: float,
    max_steps: int,
    max_completion_length: int,
    learning_rate: float = 1e-3,
    progress: Callable[[int, float], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> Path:
    """Path of the warm-started tiny model for this data, building and caching it if needed; ``log`` hears only of a build."""
    recipe = {"arch": ARCH_VERSION, "data": data_key, "target": target_accuracy, "max_steps": max_steps,
              "max_completion_length": max_completion_length, "learning_rate": learning_rate, **WARMSTART}
    digest = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]
    path = cache_root() / "builtin-tiny" / digest
    if (path / "config.json").is_file():
        return path
    if log is not None:
        log("Preparing the built-in tiny model (warm-started once on the task's train split, then cached) ...")
    tokenizer = build_tokenizer()
    # fork_rng: building the model must not move the caller's RNG, or a run that builds it would
    # sample differently from the same run that finds it cached.
    with torch.random.fork_rng():
        model = build_model(tokenizer, seed=WARMSTART["seed"])
        stats = warm_start(model, tokenizer, train, target_accuracy=target_accuracy, max_steps=max_steps,
                           max_completion_length=max_completion_length, learning_rate=learning_rate, progress=progress)
    # Write beside the final path, then rename: a crash never leaves a half-written cache entry.
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{digest}-"))
    model.save_pretrained(tmp)
    tokenizer.save_pretrained(tmp)
    (tmp / "warmstart.json").write_text(json.dumps({**recipe, **stats}, indent=2))
    try:
        os.replace(tmp, path)
    except OSError:  # another process finished the same entry first
        shutil.rmtree(tmp, ignore_errors=True)
    return path
