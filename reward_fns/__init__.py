"""Reward functions for grpo-lm, and the registry that names them.

The contract is TRL's, so a TRL reward function runs here unchanged. The trainer calls every
reward function with keywords::

    fn(prompts=[...], completions=[...], completion_ids=[[...], ...], trainer_state=..., log_metric=..., log_extra=...,
       **columns) -> list[float | None]

``columns`` are the dataset row's columns (``answer`` among them), each a list aligned with
``completions``, their values as the dataset holds them (an int column gives ints). ``trainer_state`` is the trainer's
``transformers.TrainerState`` (``global_step``: the steps done, ``epoch``, ``max_steps``, ...). ``log_metric(name, value)``
adds one number to the step's metrics row (the mean over the step's calls and processes); ``log_extra(column, values)``
adds a column, one value per completion, to the logged completions (``completions.jsonl``). ``None``
means "this function abstains for this sample". A function that takes only what it needs and
``**kwargs`` is fine (``def reward_len(completions, **kwargs)``). ``async def`` functions are
awaited concurrently. Each call may run ``reward_timeout`` seconds (300 by default). Parametrised rewards are factories
(``exact_match(lowercase=True)``) that return such a function.

With conversational data, ``prompts`` are the message lists and ``completions`` are
``[{"role": "assistant", "content": text}]`` per sample, as in TRL; the built-ins accept both
forms, and :func:`completion_text` gives a completion's text in either.
"""

from reward_fns import code_execution, correctness, partial_credit, shaping  # noqa: F401  (importing registers the built-ins)
from reward_fns.conversation import completion_text
from reward_fns.registry import REWARD_FUNCS, RewardFunc, RewardSpecError, load_reward_func, register

__all__ = ["REWARD_FUNCS", "RewardFunc", "RewardSpecError", "completion_text", "load_reward_func", "register"]
