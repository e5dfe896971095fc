"""Shared fixtures: a tiny untrained model and a small dataset, built locally (no hub)."""

import json
from pathlib import Path

import pytest
import torch

from grpo_lm.lm.tiny_model import build_model, build_tokenizer


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    # Built-in models built by tests go to a per-session temporary cache, never ~/.cache.
    monkeypatch.setenv("GRPO_LM_CACHE", str(tmp_path_factory.getbasetemp() / "grpo_lm_cache"))
    torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    """An untrained character-level Llama saved like a hub checkpoint."""
    path = tmp_path_factory.mktemp("tiny_model")
    tokenizer = build_tokenizer()
    build_model(tokenizer, seed=0).save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def sevens_jsonl(tmp_path_factory) -> Path:
    """A JSONL task whose answer is always '777': a random model must discover the digit 7."""
    path = tmp_path_factory.mktemp("data") / "sevens.jsonl"
    rows = [{"prompt": f"q{i}:", "answer": "777", "source": "test"} for i in range(64)]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


CHATML = ("{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>' + '\n' }}{% endfor %}"
          "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}")
"""Qwen's ChatML chat template (without its default system message)."""


CHATML_TOOLS = (
    "{%- if tools %}{{- '<|im_start|>system\n' }}{%- if messages[0].role == 'system' %}{{- messages[0].content + '\n\n' }}{%- endif %}"
    "{{- '# Tools\n<tools>' }}{%- for tool in tools %}{{- '\n' + (tool | tojson) }}{%- endfor %}"
    "{{- '\n</tools>\nCall a tool as <tool_call>\n{\"name\": <name>, \"arguments\": <object>}\n</tool_call><|im_end|>\n' }}"
    "{%- elif messages[0].role == 'system' %}{{- '<|im_start|>system\n' + messages[0].content + '<|im_end|>\n' }}{%- endif %}"
    "{%- for message in messages %}"
    "{%- if message.role == 'system' and loop.first %}"
    "{%- elif message.role == 'assistant' and message.tool_calls %}{{- '<|im_start|>assistant' }}"
    "{%- if message.content %}{{- '\n' + message.content }}{%- endif %}"
    "{%- for call in message.tool_calls %}{{- '\n<tool_call>\n{\"name\": \"' + call.function.name + '\", \"arguments\": ' }}"
    "{{- call.function.arguments | tojson }}{{- '}\n</tool_call>' }}{%- endfor %}{{- '<|im_end|>\n' }}"
    "{%- elif message.role == 'tool' %}{%- if loop.first or messages[loop.index0 - 1].role != 'tool' %}{{- '<|im_start|>user' }}{%- endif %}"
    "{{- '\n<tool_response>\n' + message.content + '\n</tool_response>' }}"
    "{%- if loop.last or messages[loop.index0 + 1].role != 'tool' %}{{- '<|im_end|>\n' }}{%- endif %}"
    "{%- else %}{{- '<|im_start|>' + message.role + '\n' + message.content + '<|im_end|>\n' }}{%- endif %}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\n' }}{%- endif %}")
"""Our own ChatML template with tools, laid out as Qwen2.5's: the tools' JSON schemas in a system turn, an assistant's
``tool_calls`` as ``<tool_call>`` JSON blocks, and ``tool`` messages as ``<tool_response>`` blocks of one user turn."""


def build_chat_model(path: Path, template: str, corpus: list[str], vocab_size: int, context: int, eos_bias: float | None = None) -> Path:
    """An untrained 2-layer Qwen2 (q/k/v biases: not a plain Llama) with a byte-level BPE tokenizer trained on ``corpus``, the chat
    ``template``, EOS <|im_end|> and pad <|endoftext|>, as Qwen's chat models have; saved like a hub checkpoint. ``eos_bias`` is
    added to EOS's logit (the generation config's ``sequence_bias``, which only ``model.generate`` applies, so the trainer's
    fast_decoder check sends such a model down transformers' path by itself)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2Config, Qwen2ForCausalLM

    # A byte-level BPE trained here, as Qwen's is: AutoTokenizer rebuilds Qwen2's tokenizer from its vocabulary and merges.
    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    backend = Tokenizer(models.BPE())
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    backend.decoder = decoders.ByteLevel()
    backend.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials,
                                                            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False))
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                        additional_special_tokens=["<|im_start|>"], model_max_length=context)
    tokenizer.chat_template = template
    config = Qwen2Config(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                         num_key_value_heads=2, max_position_embeddings=context, tie_word_embeddings=True, eos_token_id=tokenizer.eos_token_id,
                         pad_token_id=tokenizer.pad_token_id, bos_token_id=None)
    torch.manual_seed(0)
    model = Qwen2ForCausalLM(config)
    if eos_bias is not None:
        model.generation_config.sequence_bias = [[[tokenizer.eos_token_id], eos_bias]]
    model.save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_chat_model_dir(tmp_path_factory) -> Path:
    """:func:`build_chat_model` with the plain ChatML template (no tools) and a 256-token context."""
    corpus = [f"system\nuser\nassistant\nWhat is {a}+{b}? {a + b}\n" for a in range(0, 100, 7) for b in range(0, 100, 11)]
    return build_chat_model(tmp_path_factory.mktemp("tiny_chat_model"), CHATML, corpus, vocab_size=300, context=256)


@pytest.fixture(scope="session")
def tiny_tool_chat_model_dir(tmp_path_factory) -> Path:
    """:func:`build_chat_model` with :data:`CHATML_TOOLS`, a BPE that has seen tool schemas, calls and results, a 1024-token
    context (a tool's schema alone is some 100 tokens), and EOS's logit raised by 4 in ``model.generate``, so that the
    untrained model ends some turns within a few tokens and its episodes go on."""
    from transformers.utils import get_json_schema

    from grpo_lm.lm.environments import add

    schema = json.dumps(get_json_schema(add))
    corpus = [f"system\n# Tools\n<tools>\n{schema}\n</tools>\nCall a tool as <tool_call>\n{{\"name\": <name>, \"arguments\": <object>}}\n"
              f"</tool_call>\nuser\nWhat is {a}+{b}?\nassistant\n<tool_call>\n{{\"name\": \"add\", \"arguments\": "
              f"{{\"a\": {a}, \"b\": {b}}}}}\n</tool_call>\nuser\n<tool_response>\n{a + b}\n</tool_response>\n{a + b}\n"
              for a in range(0, 100, 7) for b in range(0, 100, 11)]
    return build_chat_model(tmp_path_factory.mktemp("tiny_tool_chat_model"), CHATML_TOOLS, corpus, vocab_size=600, context=1024, eos_bias=4.0)

