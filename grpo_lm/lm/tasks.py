"""Toy tasks and user datasets, both as ``datasets.Dataset`` pairs with prompt and answer columns.

A built-in task is a deterministic generator of (prompt, answer) rows plus the task's correctness
check and default rewards. Its held-out split is disjoint from the train split (for addition, no
(a, b) pair appears in both), so held-out accuracy measures generalisation, not recall.

Any other dataset works through ``dataset_name`` (a local JSONL/JSON/CSV/Parquet file, a directory
written by ``Dataset.save_to_disk``, or a hub id) or, from Python, as ``datasets.Dataset`` objects
(:func:`prepare_splits`). Its prompt and answer columns are renamed to ``prompt`` and ``answer``;
every other column is kept and reaches the reward functions as a keyword. A prompt is text or, as
in TRL, a conversation: a list of ``{"role", "content"}`` messages (:mod:`grpo_lm.lm.chat`). The
answer column is optional: without it a run trains on its rewards alone and reports no accuracy.
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from datasets import Dataset, DatasetDict

from grpo_lm.errors import ConfigError
from grpo_lm.lm.chat import check_prompt, is_conversational
from reward_fns.correctness import normalize


@dataclass(frozen=True)
class Task:
    """A toy task: how to build its rows, how to judge an answer, which rewards it trains on."""

    name: str
    description: str
    make_rows: Callable[[random.Random], tuple[list[dict[str, str]], list[dict[str, str]]]]
    """Given a seeded RNG, return (train rows, held-out rows)."""
    default_rewards: tuple[str, ...]
    environment: str | None = None
    """The environment that plays the task's episodes (:mod:`grpo_lm.lm.environments`); None: single-turn."""


def has_answers(data: DatasetDict) -> bool:
    """Whether the data has reference answers, so that correctness (accuracy) can be measured."""
    return "answer" in data["train"].column_names


def overlapping_prompts(data: DatasetDict) -> int:
    """How many held-out prompts also appear in the train split (a dataset with repeated prompts splits into overlapping halves)."""
    import json

    seen = {json.dumps(p, sort_keys=True) for p in data["train"]["prompt"]}
    return sum(json.dumps(p, sort_keys=True) in seen for p in data["test"]["prompt"])


def is_correct(completion: str, answer: Any) -> bool:
    """The correctness check of every built-in task and of user datasets: exact match, stripped, with the answer as text (the
    column reaches the reward functions as the dataset holds it, an int as an int, as in TRL)."""
    return normalize(completion) == normalize(str(answer))


def _addition_rows(rng: random.Random) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    # All 10,000 ordered pairs of two-digit-or-less operands, split once: 1,000 held out.
    pairs = [(a, b) for a in range(100) for b in range(100)]
    rng.shuffle(pairs)
    rows = [{"prompt": f"{a}+{b}=", "answer": str(a + b)} for a, b in pairs]
    return rows[1000:], rows[:1000]


def _addition_chat_rows(rng: random.Random) -> tuple[list[dict], list[dict]]:
    # The addition task's pairs and split, asked as a user's chat message.
    train, test = _addition_rows(rng)

    def chat(row: dict[str, str]) -> dict:
        return {"prompt": [{"role": "user", "content": f"What is {row['prompt'][:-1]}?"}], "answer": row["answer"]}

    return [chat(r) for r in train], [chat(r) for r in test]


SUMS_QUESTIONS = ("What is {a} + {b}?", "Compute {a} + {b}.", "{a} + {b} = ?", "Add {a} and {b}.")


def _sums_chat_rows(rng: random.Random) -> tuple[list[dict], list[dict]]:
    # Single-digit pairs, each asked four ways; 50 of the 100 pairs (200 prompts) are held out whole, so no held-out
    # question is a rephrasing of a trained one. A pretrained chat model knows these sums but answers "3 + 4 = 7".
    pairs = [(a, b) for a in range(10) for b in range(10)]
    rng.shuffle(pairs)

    def rows(part: list[tuple[int, int]]) -> list[dict]:
        return [{"prompt": [{"role": "user", "content": q.format(a=a, b=b) + " Reply with the number only."}], "answer": str(a + b)}
                for a, b in part for q in SUMS_QUESTIONS]

    return rows(pairs[50:]), rows(pairs[:50])


def _unique_strings(rng: random.Random, alphabet: str, lengths: tuple[int, int], count: int) -> list[str]:
    seen: set[str] = set()
    while len(seen) < count:
        seen.add("".join(rng.choice(alphabet) for _ in range(rng.randint(*lengths))))
    out = sorted(seen)
    rng.shuffle(out)
    return out


def _reversal_rows(rng: random.Random) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    words = _unique_strings(rng, "abcdefghijklmnopqrstuvwxyz", (3, 6), 21000)
    rows = [{"prompt": f"rev:{w}=", "answer": w[::-1]} for w in words]
    return rows[1000:], rows[:1000]


def _sorting_rows(rng: random.Random) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    words = _unique_strings(rng, "0123456789", (4, 6), 21000)
    rows = [{"prompt": f"sort:{w}=", "answer": "".join(sorted(w))} for w in words]
    return rows[1000:], rows[:1000]


def _tool_addition_rows(rng: random.Random) -> tuple[list[dict], list[dict]]:
    # 3-4 digit sums, which the tiny model cannot learn to add in a warm start; 1,000 held-out pairs, none in the train split.
    # A third of the train rows carry a tool-use demonstration (call, result, answer); the rest are answered directly.
    pairs: set[tuple[int, int]] = set()
    while len(pairs) < 21000:
        pairs.add((rng.randint(100, 9999), rng.randint(100, 9999)))
    ordered = sorted(pairs)
    rng.shuffle(ordered)

    def row(a: int, b: int, demo: bool) -> dict:
        calls = [f"<tool>add({a},{b})</tool>", f"[{a + b}]", str(a + b)] if demo else []
        return {"prompt": f"{a}+{b}=", "answer": str(a + b), "demonstration": calls}

    return [row(a, b, rng.random() < 1 / 3) for a, b in ordered[1000:]], [row(a, b, False) for a, b in ordered[:1000]]


CODE_TEMPLATE = "def f(x):\n    return {completion}\n"
"""The code task's program: the completion is the body of ``f``'s return (code_tests' ``code_template`` column)."""


def code_expression(a: int, b: int) -> str:
    """The shortest way to write a*x + b in Python, the code task's answer.

    >>> code_expression(2, 1), code_expression(-1, 0), code_expression(0, -5), code_expression(0, 0), code_expression(1, -3)
    ('2*x+1', '-x', '-5', '0', 'x-3')
    """
    terms = ([{1: "x", -1: "-x"}.get(a, f"{a}*x")] if a else []) + ([str(b)] if b else [])
    return "+".join(terms).replace("+-", "-") or "0"


def _code_rows(rng: random.Random) -> tuple[list[dict], list[dict]]:
    # f(x) = a*x + b for -9 <= a <= 9, -20 <= b <= 20: 779 functions, 200 held out whole. The prompt shows f(0) and f(1),
    # which fix the line; the tests also ask for f where the prompt does not show it. (With quadratics x*x+a*x+b too and a
    # third point, the warm start took 970 steps, some 6 minutes, to reach 0.2; these lines reached it at step 220.)
    funcs = [(a, b) for a in range(-9, 10) for b in range(-20, 21)]
    rng.shuffle(funcs)

    def row(a: int, b: int) -> dict:
        return {"prompt": f"f(0)={b} f(1)={a + b} f(x)=", "answer": code_expression(a, b),
                "tests": [[f"f({x})", str(a * x + b)] for x in (-3, -1, 0, 1, 2, 4, 7)], "code_template": CODE_TEMPLATE}

    return [row(*f) for f in funcs[200:]], [row(*f) for f in funcs[:200]]


def _guess_number_rows(rng: random.Random) -> tuple[list[dict], list[dict]]:
    # Ranges lo..hi (8-16 numbers), each secret in it a row; 40 ranges are held out whole, so no held-out prompt is trained on.
    ranges = [(lo, lo + w) for lo in range(1, 41) for w in range(7, 16)]
    rng.shuffle(ranges)

    def demo(lo: int, hi: int, secret: int) -> list[str]:
        # The midpoint first, then uniform guesses within what the feedback allows: it knows the format and the feedback, not bisection.
        out, a, z, guess = [], lo, hi, (lo + hi) // 2
        for _ in range(6):
            out.append(str(guess))
            if guess == secret:
                break
            a, z = (guess + 1, z) if guess < secret else (a, guess - 1)
            out.append("higher;" if guess < secret else "lower;")
            guess = rng.randint(a, z)
        return out if out[-1] == str(secret) else out[:-1]

    def rows(rs: list[tuple[int, int]]) -> list[dict]:
        return [{"prompt": f"guess {lo}-{hi}:", "answer": str(s), "demonstration": demo(lo, hi, s)} for lo, hi in rs for s in range(lo, hi + 1)]

    train, test = rows(ranges[40:]), rows(ranges[:40])
    rng.shuffle(train)
    return train, test


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("addition", "a+b= for 0 <= a, b <= 99, answered in decimal; 1,000 held-out pairs", _addition_rows, ("exact_match",)),
        Task("addition_chat", "addition as a conversation: the user asks 'What is a+b?', rendered with the chat template",
             _addition_chat_rows, ("exact_match",)),
        Task("reversal", "rev:w= for lowercase words of 3-6 letters, answered reversed", _reversal_rows, ("exact_match",)),
        Task("sorting", "sort:d= for 4-6 digits, answered sorted; graded per-character credit", _sorting_rows, ("char_credit",)),
        Task("sums_chat", "'What is 3 + 4? Reply with the number only.' and three rephrasings, single-digit pairs, for a pretrained "
             "chat model (configs/smollm2_sums.yaml); 50 pairs held out whole", _sums_chat_rows, ("numeric_match", "format_regex")),
        Task("tool_addition", "a+b= for 3-4 digit a, b, with an add tool (<tool>add(a,b)</tool>); warm-started on a third of tool-use "
             "demonstrations", _tool_addition_rows, (), environment="tool_addition"),
        Task("code", "f(0)=1 f(1)=3 f(x)= answered as a Python expression in x (2*x+1), run in a sandbox against 7 test points "
             "(code_tests); 200 held-out lines", _code_rows, ("code_tests",)),
        Task("guess_number", "guess lo-hi: a hidden number in 8-16, told higher; or lower; after each guess; reward falls with the turns",
             _guess_number_rows, (), environment="guess_number"),
    )
}


def get_task(name: str) -> Task:
    """Look up a built-in task; the error lists the valid names."""
    try:
        return TASKS[name]
    except KeyError:
        raise ConfigError(f"task: unknown task '{name}'; built-in tasks: {', '.join(TASKS)} (or set dataset_name)") from None


def builtin_task_data(name: str, seed: int = 0) -> DatasetDict:
    """The train and test splits of a built-in task; the same ``seed`` gives the same rows."""
    train, test = get_task(name).make_rows(random.Random(seed))
    return DatasetDict(train=Dataset.from_list(train), test=Dataset.from_list(test))


_FILE_BUILDERS = {".jsonl": "json", ".json": "json", ".csv": "csv", ".parquet": "parquet"}


def load_user_data(
    dataset_name: str,
    *,
    prompt_column: str = "prompt",
    answer_column: str = "answer",
    train_split: str = "train",
    test_split: str = "test",
    eval_fraction: float = 0.1,
    seed: int = 0,
) -> DatasetDict:
    """Load a user dataset and return train/test splits with ``prompt`` and ``answer`` columns."""
    import datasets

    path = Path(dataset_name)
    if path.suffix in _FILE_BUILDERS:
        if not path.is_file():
            raise ConfigError(f"dataset_name: no such file '{dataset_name}'")
        if _has_no_rows(path):
            raise ConfigError(f"dataset_name: '{dataset_name}' is empty; it needs rows with '{prompt_column}' and '{answer_column}' columns")
        try:
            loaded = datasets.load_dataset(_FILE_BUILDERS[path.suffix], data_files=str(path))
        except Exception as exc:  # noqa: BLE001 - each builder fails its own way on a malformed file; the file is what to name
            detail = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else "no rows could be read"
            raise ConfigError(f"dataset_name: could not read '{dataset_name}' as {path.suffix[1:]} ({type(exc).__name__}: {detail})") from None
    elif path.is_dir() and (path / "dataset_dict.json").is_file():
        loaded = datasets.load_from_disk(str(path))
    elif path.is_dir() and (path / "dataset_info.json").is_file():
        loaded = DatasetDict(train=datasets.load_from_disk(str(path)))
    else:
        try:
            loaded = datasets.load_dataset(dataset_name)
        except Exception as exc:  # noqa: BLE001 - hub and builder errors vary; the message is what matters
            raise ConfigError(f"dataset_name: could not load '{dataset_name}' as a file, directory or hub id ({type(exc).__name__})") from None
    if train_split not in loaded:
        raise ConfigError(f"dataset_train_split: '{dataset_name}' has no split '{train_split}'; it has {', '.join(loaded)}")
    return prepare_splits(loaded[train_split], loaded[test_split] if test_split in loaded else None, name=f"'{dataset_name}'",
                          prompt_column=prompt_column, answer_column=answer_column, eval_fraction=eval_fraction, seed=seed,
                          split_names=(train_split, test_split))


def prepare_splits(
    train: Dataset,
    test: Dataset | None,
    *,
    name: str,
    prompt_column: str = "prompt",
    answer_column: str = "answer",
    eval_fraction: float = 0.1,
    seed: int = 0,
    split_names: tuple[str, str] = ("train", "test"),
    option: str = "dataset_name",
) -> DatasetDict:
    """Checked train/test splits with ``prompt`` (and, where the data has it, ``answer``) columns.

    Without ``test``, ``eval_fraction`` of ``train`` is held out; ``eval_fraction`` 0 holds nothing out (a run without
    evaluation trains on all of its data, as TRL does) and leaves ``test`` empty. Every prompt is checked to be text
    or well-formed messages, the same kind in both splits; errors name the option the data came
    from (``dataset_name``, or the API's ``train_dataset``), the data (``name``), split and row.
    """
    for ds, argument in ((train, "train_dataset"), (test, "eval_dataset")):
        if ds is not None and not isinstance(ds, Dataset):
            raise ConfigError(f"{argument}: expected a datasets.Dataset, got {type(ds).__name__}")
    _check_columns(train, name, split_names[0], prompt_column, answer_column, option)
    if test is not None:
        _check_columns(test, name, split_names[1], prompt_column, answer_column, "eval_dataset" if option == "train_dataset" else option)
    elif eval_fraction == 0:
        test = train.select([])
    else:
        if len(train) < 2:
            raise ConfigError(f"{option}: {name} has {len(train)} row(s); at least 2 are needed to hold one out for evaluation")
        split = train.train_test_split(test_size=eval_fraction, seed=seed)
        train, test = split["train"], split["test"]
    out = {}
    for split_name, ds in (("train", train), ("test", test)):
        renames = {c: n for c, n in ((prompt_column, "prompt"), (answer_column, "answer")) if c != n and c in ds.column_names}
        ds = ds.rename_columns(renames) if renames else ds
        out[split_name] = ds
    kinds = set()
    for split_name, ds in out.items():
        for i, prompt in enumerate(ds["prompt"]):
            check_prompt(prompt, f"{name} {split_name} row {i}")
            kinds.add(is_conversational(prompt))
    if len(kinds) > 1:
        raise ConfigError(f"prompt: {name} mixes text prompts and conversations; give every prompt in one form")
    if ("answer" in out["train"].column_names) != ("answer" in out["test"].column_names):
        raise ConfigError(f"answer_column: {name} has '{answer_column}' in one split only; give it in both or in neither")
    return DatasetDict(out)


def _has_no_rows(path: Path) -> bool:
    """True for a data file without one row: blank, a CSV header alone, or a parquet file of 0 rows.

    The ``datasets`` loaders fail on those with a generic error that does not say the file is empty.
    Only the first lines (or the parquet footer) are read, so a large file costs nothing here.
    """
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        try:
            return pq.ParquetFile(path).metadata.num_rows == 0
        except Exception:  # noqa: BLE001 - not a readable parquet file: the loader's error below names it
            return False
    needed = 2 if path.suffix == ".csv" else 1  # a CSV's first line is its header
    with path.open(errors="replace") as f:
        return len(list(itertools.islice((line for line in f if line.strip()), needed))) < needed


def _check_columns(ds: Dataset, name: str, split: str, prompt_column: str, answer_column: str, option: str) -> None:
    # The answer column may be absent (no accuracy then), unless it was named on purpose.
    for col, option in ((prompt_column, "prompt_column"), *(((answer_column, "answer_column"),) if answer_column != "answer" else ())):
        if col not in ds.column_names:
            raise ConfigError(f"{option}: {name} has no column '{col}'; its columns are {', '.join(ds.column_names)}")
    if len(ds) == 0:
        raise ConfigError(f"{option}: the {split} split of {name} is empty")
