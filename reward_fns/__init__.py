"""Reward functions for grpo-lm, and the registry that names them.

The contract is TRL's, so a TRL reward function runs here unchanged::

    fn(prompts: list[str], completions: list[str], completion_ids: list[list[int]] | None = None,
       **kwargs) -> list[float | None]

``kwargs`` carries every column of the dataset row (``answer`` among them) as a list aligned with
``completions``, and ``trainer_state`` (a mapping with ``step``). A ``None`` means "this function
abstains for this sample". Parametrised rewards are factories that return such a function.
"""

from reward_fns.correctness import exact_match
from reward_fns.partial_credit import char_credit
from reward_fns.registry import REWARD_FUNCS, RewardFunc, get_reward_func

__all__ = ["REWARD_FUNCS", "RewardFunc", "char_credit", "exact_match", "get_reward_func"]
