"""TRL's ``generation_kwargs``: the keys that set an option of ours, the ones passed to ``generate`` as they are, and the
ones refused because they would break the rollout, each with its reason."""

from __future__ import annotations

import difflib
from typing import Any

from grpo_lm.errors import ConfigError
from grpo_lm.trl_options import same_value

GENERATE_OPTIONS: dict[str, str] = {"min_new_tokens": "min_completion_length", "temperature": "temperature", "top_p": "top_p",
                                    "top_k": "top_k", "min_p": "min_p", "repetition_penalty": "repetition_penalty"}
"""generation_kwargs keys that set an option of ours, where the command has it (TRL's generation_kwargs win over its fields)."""


ROLLOUT_VALUES: dict[str, Any] = {"do_sample": True, "num_beams": 1, "num_return_sequences": 1, "use_cache": True, "disable_compile": True,
                                  "return_dict_in_generate": False, "output_scores": False, "output_logits": False,
                                  "output_attentions": False, "output_hidden_states": False}
"""generate keywords that the rollout sets itself: accepted (and dropped) at the rollout's own value, refused at any other."""


_BEAMS = ("num_beams", "num_beam_groups", "diversity_penalty", "length_penalty", "early_stopping", "constraints", "force_words_ids", "low_memory")
_ASSISTED = ("assistant_confidence_threshold", "assistant_early_exit", "assistant_ensemble_weight", "assistant_lookbehind", "target_lookbehind",
             "num_assistant_tokens", "num_assistant_tokens_schedule", "prompt_lookup_num_tokens", "max_matching_ngram_size", "is_assistant",
             "speculation_type", "use_mtp")
_CACHE = ("use_cache", "cache_implementation", "cache_config", "max_cache_len", "compile_config", "disable_compile", "prefill_chunk_size",
          "continuous_batching_config")
REFUSED_GENERATE_KEYS: dict[str, str] = {
    **dict.fromkeys(("max_new_tokens", "max_length"), "max_completion_length sets the completions' length; set it instead"),
    "num_return_sequences": "num_generations sets the completions per prompt; set it instead",
    "do_sample": "training samples (and evaluation decodes greedily) whatever it says; remove it",
    **dict.fromkeys(("eos_token_id", "pad_token_id", "bos_token_id", "decoder_start_token_id"),
                    "the rollout sets it, and every EOS id of the model's generation_config ends a completion; set them there"),
    "stop_strings": "a completion ends at an EOS id, and its mask would run past a stop string; remove it",
    **dict.fromkeys(("return_dict_in_generate", "output_scores", "output_logits", "output_attentions", "output_hidden_states"),
                    "it changes what generate returns to the rollout; remove it"),
    **dict.fromkeys(_BEAMS, "beam search ranks sequences instead of sampling them; remove it"),
    **dict.fromkeys(("penalty_alpha", "dola_layers", "token_healing", "guidance_scale"), "a decoding method other than sampling; remove it"),
    **dict.fromkeys(_ASSISTED, "assisted (speculative) decoding is not implemented; remove it"),
    **dict.fromkeys(_CACHE, "the rollout manages generate's KV cache (a group's prompt is prefilled once); remove it"),
}
"""generate keywords that would break the rollout, each with the reason and the fix (``ROLLOUT_VALUES`` are let through at those values)."""


def take_generation_kwargs(cfg: Any) -> dict[str, Any]:
    """Check TRL's ``generation_kwargs`` and split them: the keys that name an option of ``cfg`` (:data:`GENERATE_OPTIONS`) are
    returned as ``{option: value}`` for the caller to coerce into those fields, and ``cfg.generation_kwargs`` keeps the rest,
    which :func:`grpo_lm.lm.generation.generate_keywords` passes to ``generate`` as they are.

    Refused in one line: a key that ``transformers.GenerationConfig`` does not know (with the nearest name), and one that
    would break the rollout (:data:`REFUSED_GENERATE_KEYS`), unless it is at the rollout's own value (:data:`ROLLOUT_VALUES`).
    """
    kwargs = dict(cfg.generation_kwargs or {})
    cfg.generation_kwargs = {}
    if not kwargs:
        return {}
    from transformers import GenerationConfig  # here: a second of import, paid only by a config that has generation_kwargs

    known = {k for k in vars(GenerationConfig()) if not k.startswith("_")} - {"transformers_version"}
    taken: dict[str, Any] = {}
    for key, value in kwargs.items():
        if key in GENERATE_OPTIONS and hasattr(cfg, GENERATE_OPTIONS[key]):
            taken[GENERATE_OPTIONS[key]] = value
        elif key in ROLLOUT_VALUES and same_value(value, ROLLOUT_VALUES[key]):
            continue
        elif key in REFUSED_GENERATE_KEYS:
            raise ConfigError(f"generation_kwargs: {key}={value!r} is not taken here: {REFUSED_GENERATE_KEYS[key]}")
        elif key not in known:
            near = difflib.get_close_matches(key, sorted(known), n=1)
            raise ConfigError(f"generation_kwargs: {key!r} is not a generate() option{f' (did you mean {near[0]!r}?)' if near else ''}; remove it")
        else:
            cfg.generation_kwargs[key] = value
    return taken
