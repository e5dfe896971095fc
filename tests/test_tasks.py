"""Built-in toy tasks and user datasets."""

import json

import pytest

from grpo_lm.errors import ConfigError
from grpo_lm.lm.tasks import TASKS, builtin_task_data, get_task, is_correct, load_user_data
from grpo_lm.presets import TASK_SETTINGS, task_presets


@pytest.mark.parametrize("name", sorted(TASKS))
def test_builtin_tasks_have_disjoint_held_out_splits(name):
    data = builtin_task_data(name)
    assert set(data["train"].column_names) >= {"prompt", "answer"}
    assert len(data["test"]) >= 200
    key = json.dumps  # a conversational prompt is a list of messages
    assert not {key(p) for p in data["train"]["prompt"]} & {key(p) for p in data["test"]["prompt"]}
    assert builtin_task_data(name)["test"][:5] == data["test"][:5]  # deterministic


def test_addition_answers_are_sums():
    row = builtin_task_data("addition")["test"][0]
    a, b = row["prompt"].rstrip("=").split("+")
    assert int(row["answer"]) == int(a) + int(b)


def test_addition_chat_asks_the_addition_pairs_as_a_user_message():
    plain, chat = builtin_task_data("addition")["test"][0], builtin_task_data("addition_chat")["test"][0]
    assert chat["prompt"] == [{"role": "user", "content": f"What is {plain['prompt'][:-1]}?"}] and chat["answer"] == plain["answer"]


def test_every_builtin_task_has_its_preset_settings_and_no_other_name_does():
    assert set(TASK_SETTINGS) == set(TASKS)
    assert task_presets({"task": "tool_addition"}, "addition")["max_turns"] == 3  # the task's own, over the shared preset
    assert task_presets({}, "addition")["max_completion_length"] == 8 and task_presets({"task": "nope"}, "addition") == {}
    assert "prompts_per_step" not in task_presets({"per_device_train_batch_size": 8}, "addition")  # its TRL alias was given


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(ConfigError, match="addition, addition_chat, reversal, sorting"):
        get_task("multiplication")


def test_jsonl_without_test_split_gets_a_held_out_slice(tmp_path):
    path = tmp_path / "d.jsonl"
    path.write_text("".join(json.dumps({"question": f"{i}?", "solution": i, "extra": "x"}) + "\n" for i in range(50)))
    data = load_user_data(str(path), prompt_column="question", answer_column="solution", eval_fraction=0.2)
    assert len(data["train"]) == 40 and len(data["test"]) == 10
    assert {"prompt", "answer", "extra"} <= set(data["train"].column_names)
    answer = data["test"][0]["answer"]
    assert isinstance(answer, int) and is_correct(f" {answer}", answer)  # kept as the data holds it (TRL's); matched as text


def test_csv_works_too(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("prompt,answer\n" + "".join(f"{i}+1=,{i + 1}\n" for i in range(20)))
    assert len(load_user_data(str(path))["train"]) == 18


def test_bad_datasets_name_the_problem(tmp_path):
    path = tmp_path / "d.jsonl"
    path.write_text(json.dumps({"q": "1", "a": "2"}) + "\n")
    with pytest.raises(ConfigError, match="prompt_column: .* has no column 'prompt'; its columns are q, a"):
        load_user_data(str(path))
    with pytest.raises(ConfigError, match="no such file"):
        load_user_data(str(tmp_path / "missing.jsonl"))
