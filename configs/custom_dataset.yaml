# Any local JSONL/CSV/Parquet file (or hub dataset id) with a question and an answer column.
# Run: grpo-lm train --config configs/custom_dataset.yaml --dataset_name path/to/data.jsonl
# With builtin:tiny, the model is warm-started on the file's own train split first.
dataset_name: data.jsonl
prompt_column: question
answer_column: answer
reward_funcs: [exact_match]
