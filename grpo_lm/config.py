"""Every option of ``grpo-lm train``, each field with the one-line docstring that is its ``--help`` (``eval``'s and
``generate``'s, which share the base classes here, are :mod:`grpo_lm.inference_config`).

The options shared by the commands live in small base dataclasses (model, task, rewards, sampling), so a name means the
same thing everywhere and is documented once; each command's config combines the ones it reads. A ``# --- Title ---``
comment heads each section of fields, as ``--help`` lists them.

The names follow TRL's ``GRPOConfig`` (and its ``TrainingArguments``) wherever the concept is the same, with TRL's
meaning, beside the project's own (``prompts_per_step``, ``dtype``, ``device``). Every option that TRL 1.20 also has
defaults to TRL's value (``learning_rate`` 1e-6, ``loss_type`` dapo, ``seed`` 42, 3 epochs, ...), but for
:data:`grpo_lm.trl_options.TRL_DEFAULT_EXCEPTIONS`, each with its reason; ``tests/test_trl_defaults.py`` compares them.
A TRL option that grpo-lm does not implement is refused in one line unless given at TRL's default. Configs built in
Python are checked like YAML and flags: every value is coerced to its field's type or refused with a ConfigError.
There is no prompt-length cap unless ``max_prompt_length`` is given.

The built-in tasks keep the values they were tuned with (learning rate 1e-4, 8 tokens, the ``grpo`` loss, seed 0, 800
steps, ...), applied to every option the user did not set: :mod:`grpo_lm.presets`. Held-out evaluation
(``eval_strategy``, ``eval_steps`` as TRL's) is greedy on ``num_eval_prompts`` prompts, before the first step and after
the last as well as at each ``eval_strategy`` point; it runs when ``eval_strategy`` is not ``no`` or ``num_eval_prompts``
is given, and the built-in preset turns it on. The checks live in :mod:`grpo_lm.config_checks`; TRL's spellings and
names in :mod:`grpo_lm.trl_options`.
"""

from __future__ import annotations

import copy
import math
import os
import typing
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from grpo_lm.advantages import BASELINES, SCALES
from grpo_lm.argparsing import coerce
from grpo_lm.config_checks import (
    check_batch_shape,
    check_field_types,
    check_grpo_options,
    check_model_options,
    check_reward_options,
    check_sampling_options,
    check_task_options,
    checked_options,
)
from grpo_lm.generation_kwargs import take_generation_kwargs
from grpo_lm.losses import LOSS_TYPES
from grpo_lm.objective_config import ObjectiveConfig
from grpo_lm.presets import apply_task_presets, task_presets
from grpo_lm.trainer_config import TrainerConfig, resolve_trainer_options
from grpo_lm.trl_options import normalise_trl_values, resolve_trl_names, take_trl_model_options

DEFAULT_NUM_EVAL_PROMPTS = 500
"""Held-out prompts scored at each evaluation when num_eval_prompts is not given."""


@dataclass
class ModelConfig:
    """Which model to load, and where."""

    # --- model, device and seed ---
    model_name_or_path: str = "builtin:tiny"
    """A local directory or hub id loadable by AutoModelForCausalLM, or `builtin:tiny` for the offline character-level model, built and warm-started on the task on first use and cached."""
    trust_remote_code: bool = False
    """Allow a model or tokenizer to run code shipped with its files. Off unless you trust the source."""
    dtype: Literal["float32", "bfloat16", "float16"] = "float32"
    """Weights dtype. bfloat16 halves memory on recent GPUs and CPUs; float32 is exact and the CPU default."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where to run: `auto` takes a GPU when one is visible, else the CPU."""
    use_cpu: bool = False
    """TRL's name for device: cpu."""
    gguf_file: str | None = None
    """A GGUF file inside the model_name_or_path directory (TRL's model_init_kwargs gguf_file); model_name_or_path may also name a .gguf file itself. Needs the gguf extra."""
    model_init_kwargs: dict | None = None
    """TRL's from_pretrained keywords: dtype (or torch_dtype), trust_remote_code and gguf_file are taken and set those options; other keys are refused."""

    seed: int = 42
    """Seed for data order, sampling and initialisation; the same seed gives the same run on CPU (TRL's default 42; the built-in tasks' preset 0)."""

    # --- built-in model (builtin:tiny) ---
    warmstart_target_accuracy: float = 0.2
    """The built-in model's supervised warm start stops once greedy accuracy on a validation slice reaches this, leaving room for RL to show a gain."""
    warmstart_max_steps: int = 3000
    """Upper bound on supervised warm-start steps for the built-in model."""
    warmstart_learning_rate: float = 1e-3
    """AdamW learning rate of the built-in model's warm start (tool_addition's preset 3e-4: at 1e-3 its warm start did not reach the target within 5 minutes)."""

    def __post_init__(self) -> None:
        take_trl_model_options(self)
        check_model_options(self)


@dataclass
class TaskConfig:
    """What the model is asked, and how long its answers may be."""

    @classmethod
    def presets(cls, values: dict[str, Any]) -> dict[str, Any]:
        """The built-in task's preset for the options not in ``values`` (:func:`grpo_lm.presets.task_presets`)."""
        return task_presets(values, cls.task)

    # --- data ---
    task: str = "addition"
    """Built-in toy task (addition, addition_chat, reversal, sorting, sums_chat, code: a Python expression run against test cases; multi-turn: tool_addition, guess_number). Its data, correctness check and default rewards are used unless dataset_name is set; a multi-turn task also sets max_turns, max_completion_length and max_transcript_length unless they are given (guess_number also warmstart_target_accuracy 0.45 and beta 0.04)."""
    dataset_name: str | None = None
    """A local .jsonl/.json/.csv/.parquet file, a local dataset directory, or a hub dataset id, with prompt and answer columns. Overrides the built-in task's data."""
    dataset_train_split: str = "train"
    """Split of dataset_name to train on."""
    dataset_test_split: str = "test"
    """Held-out split of dataset_name; when it is missing, eval_fraction of the train split is held out."""
    eval_fraction: float = 0.1
    """Fraction of a dataset without a test split held out for evaluation; a run that never evaluates holds nothing out and trains on it all, as TRL."""
    prompt_column: str = "prompt"
    """Column of the dataset holding the prompt: text, or a conversation (a list of {"role", "content"} messages, rendered with the tokenizer's chat template)."""
    answer_column: str = "answer"
    """Column holding the reference answer that the correctness check (accuracy) compares against; a dataset without it trains on its rewards alone, with no accuracy."""
    chat_template_kwargs: dict | None = None
    """Extra keywords for the chat template when conversational prompts are rendered, e.g. {"enable_thinking": false} (JSON on the command line)."""

    # --- completion and prompt lengths ---
    max_completion_length: int = 512
    """Most new tokens sampled per completion; a completion that hits it without EOS counts as clipped (TRL's 512; the built-in tasks' preset 8)."""
    min_completion_length: int = 0
    """EOS is forbidden before this many new tokens, in training, evaluation and generate (generate's min_new_tokens); 0, as TRL, lets a completion be EOS alone (the built-in tasks' preset 1). Equal to max_completion_length, every completion has that length, as benchmarks want."""
    generation_kwargs: dict | None = None
    """TRL's extra generate() keywords, which win over the options they name (min_new_tokens sets min_completion_length; temperature, top_p, top_k, min_p, repetition_penalty set theirs); the others (no_repeat_ngram_size, suppress_tokens, ...) go to generate, which then samples instead of fast_decoder; a key that generate does not know or that would break the rollout (max_new_tokens, num_return_sequences, do_sample false, output_*) is refused."""
    max_prompt_length: int | None = None
    """Prompts longer than this many tokens (after the chat template) are refused before training starts; default none (TRL has no such cap): only the model's context limits a prompt and its completion."""

    def __post_init__(self) -> None:
        self.chat_template_kwargs = dict(self.chat_template_kwargs or {})  # TRL's None: no extra keywords
        hints = typing.get_type_hints(type(self))
        for name, value in take_generation_kwargs(self).items():  # the keys that name an option set it; generate gets the rest
            setattr(self, name, coerce("generation_kwargs", value, hints[name]))
        check_task_options(self)


@dataclass
class RewardConfig:
    """How answers are scored, in training and held-out evaluation (``train`` and ``eval``; ``generate`` scores nothing)."""

    # --- rewards and evaluation ---
    reward_funcs: list[str] = field(default_factory=list)
    """Reward functions: registered names (see `grpo-lm rewards`), `package.module:function`, or `path/to/file.py:function` (that file is executed as code); or reward models: a directory that save_pretrained wrote (an AutoModelForSequenceClassification with num_labels 1, its tokenizer beside it) or a hub id. Empty means the task's default."""
    reward_weights: list[float] | None = None
    """One weight per reward function for their weighted sum; default all 1."""
    reward_kwargs: dict = field(default_factory=dict)
    """Factory parameters per reward_funcs entry, e.g. {"numeric_match": {"tolerance": 0.5}} (JSON on the command line)."""
    reward_timeout: float = 300.0
    """Seconds each call of a reward function (or reward model) may run, in training and evaluation; one that runs past it stops the run with one line naming it (its checkpoints intact, so --resume continues). 0 waits forever, as TRL does."""

    def __post_init__(self) -> None:
        check_reward_options(self)


@dataclass
class SamplingConfig:
    """How completions are sampled."""

    # --- sampling ---
    temperature: float = 1.0
    """Sampling temperature for rollouts (evaluation is greedy)."""
    top_p: float = 1.0
    """Nucleus sampling: keep the smallest set of tokens whose probability reaches top_p."""
    top_k: int = 0
    """Keep only the k most likely tokens when sampling; 0 turns it off."""
    min_p: float | None = None
    """Min-p sampling: drop the tokens less likely than min_p times the most likely one (after temperature, top_k and top_p); null turns it off, and then a checkpoint's own generation_config min_p applies, as in TRL."""
    repetition_penalty: float = 1.0
    """Divide the logits of the tokens already in the prompt or the completion by this (multiply the negative ones), in training and evaluation; 1.0 turns it off, and a checkpoint's own generation_config value is not applied, as in TRL."""

    def __post_init__(self) -> None:
        check_sampling_options(self)


@checked_options
@dataclass
class GRPOConfig(TrainerConfig, ObjectiveConfig, SamplingConfig, RewardConfig, TaskConfig, ModelConfig):
    """Options of ``grpo-lm train``."""

    # --- groups and batch ---
    num_generations: int = 8
    """G: completions sampled per prompt, the group whose rewards are normalised together."""
    prompts_per_step: int | None = None
    """Distinct prompts per generation round; the round's batch is prompts_per_step * num_generations completions (generation_batch_size). Default: from per_device_train_batch_size (the built-in tasks' preset: 16)."""
    per_device_train_batch_size: int = 8
    """TRL's batch size: completions per process per accumulation step. Each generation round samples per_device_train_batch_size x processes x steps_per_generation / num_generations prompts (it sets prompts_per_step, unless prompts_per_step is given and this is not; TRL's default 8 is one prompt of 8 generations)."""
    steps_per_generation: int | None = None
    """TRL's: accumulation steps of per_device_train_batch_size completions that one generation round samples for; each optimizer step takes gradient_accumulation_steps of them, so a round is split into steps_per_generation / gradient_accumulation_steps optimizer steps (each passed over num_iterations times). Default gradient_accumulation_steps: one optimizer step per pass. Set it or generation_batch_size, not both."""
    generation_batch_size: int | None = None
    """TRL's: completions one generation round samples over all processes, per_device_train_batch_size x processes x steps_per_generation (it sets steps_per_generation). Default: that product."""

    # --- multi-turn environments ---
    environment: str | None = None
    """LM-mode environment that plays each completion as an episode: a built-in name (grpo-lm environments), file.py:Class or module:Class. Default: the task's own (tool_addition, guess_number), else none (single-turn)."""
    max_turns: int = 4
    """Most model turns per episode (TRL's max_tool_calling_iterations + 1); with an environment only."""
    max_transcript_length: int = 96
    """Token budget of an episode's whole transcript after the prompt: model turns and observations (each turn is still capped by max_completion_length)."""
    tool_timeout: float = 2.0
    """Seconds a tool call may run, in every tool environment (a plug-in ToolEnvironment's own default included); a slower
    one returns a timeout error to the model as its observation."""

    # --- algorithm: advantages, loss and clipping ---
    corpo_threshold: float | None = None
    """CoRPO (arXiv 2511.04439): baseline max(group mean, threshold), so an answer rewarded below the threshold never gets a positive advantage. Needs scale_rewards: none."""
    scale_rewards: Literal["group", "batch", "none"] = "group"  # TRL's true and false mean group and none
    """Divide centred rewards by the std of each group (GRPO), of the whole batch, or not at all (Dr. GRPO)."""
    unbiased_std: bool = True
    """Scale by the sample std (1/(G-1)), as TRL's nanstd; false is the population std (1/G) of the overview, the built-in tasks' preset."""
    multi_objective_aggregation: Literal["sum_then_normalize", "normalize_then_sum"] = "sum_then_normalize"
    """With several reward functions: normalise their weighted sum within the group (GRPO), or, as GDPO, standardise each function within its group, sum with the weights, and standardise the sum over the batch."""
    loss_type: Literal[LOSS_TYPES] = "dapo"  # type: ignore[valid-type]  # the names grpo_lm.losses implements, read at run time
    """TRL's default dapo = clipped surrogate, token mean over the batch; grpo = mean of per-sequence token means (the built-in tasks' preset); dr_grpo = token sum / (sequences * max_completion_length); bnpo = dapo here (TRL's local-batch token mean); luspo = token sum per sequence, mean over sequences; cispo, sapo, vespo = MiniMax-M1's capped-ratio, SAPO's soft-gated and VESPO's gamma-weighted losses; reg_grpo = Reg-GRPO's squared error between group-standardised sequence log-ratios and advantages, no clip."""
    importance_sampling_level: Literal["token", "sequence"] = "token"
    """token = per-token ratios (GRPO); sequence = GSPO's sequence ratio exp(mean token log-ratio), clipped per sequence."""
    baseline: Literal["group_mean", "ema", "gaussian", "none"] = "group_mean"
    """What is subtracted from each reward: the group mean (GRPO), a bias-corrected EMA of past batch means, a random draw from N(group mean, group std), or nothing. All but group_mean need scale_rewards batch or none."""
    baseline_ema_decay: float = 0.9
    """Decay of the ema baseline (the classic-control study used 0.9)."""
    dynamic_sampling: bool = False
    """DAPO: drop groups whose rewards are all equal and sample more prompts until prompts_per_step groups are kept."""
    max_dynamic_sampling_rounds: int = 3
    """Extra sampling rounds allowed per step for dynamic_sampling; after them the step trains on the groups it has."""
    mask_truncated_completions: bool = False
    """DAPO: leave completions that hit max_completion_length without EOS out of the loss."""
    epsilon: float = 0.2
    """Lower clip of the ratio, 1 - epsilon (and the upper one unless epsilon_high is set)."""
    epsilon_high: float | None = None
    """Upper clip 1 + epsilon_high (DAPO's clip-higher uses 0.28); default epsilon. For loss_type cispo it is the ratio's cap itself, default 5.0 (TRL's)."""
    beta: float = 0.0
    """Weight of the k3 KL to a frozen copy of the starting model (DeepSeekMath used 0.04). 0 loads no reference model."""
    use_bias_correction_kl: bool = True
    """TRL's bias-corrected KL (DeepSeek-V3.2): each token's k3 term is multiplied by its ratio exp(logp - old_logp), gradient included, so its gradient is the unbiased reverse-KL gradient; it changes the gradient whenever beta > 0, on-policy too. The built-in tasks' preset turns it off (their KL recipes were tuned without it)."""
    num_iterations: int = 1
    """mu: passes over each generation round's completions, each pass one optimizer step per steps_per_generation / gradient_accumulation_steps part of them. When a round takes more than one optimizer step, the old log-probs are computed once, before its first."""

    # --- memory and speed ---
    micro_batch_size: int = 0
    """Completions per forward/backward pass; gradients are accumulated over the batch, so it changes memory, not the maths. 0 = the whole batch. Reward models score this many rows per forward too."""
    gradient_accumulation_steps: int = 1
    """Shards of the step's prompts each process samples and backpropagates in turn, one optimizer update over all of them. Each process takes prompts_per_step / (processes x this) prompts per shard; the update is that of the whole step, so 1 process with 2 equals 2 processes with 1."""
    fsdp: str | None = None
    """TRL's FSDP switch: shard parameters, gradients and optimizer state over the processes with PyTorch's FSDP2 (fully_shard, one unit per decoder layer; checkpoints through torch.distributed.checkpoint). full_shard gathers each layer for its forward and again for its backward; shard_grad_op keeps it gathered between the two (more memory, fewer gathers). TRL's auto_wrap may follow (the wrap is always per decoder layer). See docs/scaling.md."""
    gradient_checkpointing: bool = False
    """Recompute each decoder layer's activations in the backward pass instead of storing them (non-reentrant, works with use_peft): less activation memory for one extra forward pass per backward."""
    activation_checkpointing: bool | None = None
    """TRL 1.20's (transformers 5's) name for gradient_checkpointing; when set, it decides."""
    logprob_chunk_size: int | None = None
    """Score completion tokens this many positions at a time, the output head and log-softmax recomputed per chunk in the backward pass, so no [batch, completion, vocab] float32 tensor is held; 0 = all at once; null (default) = chunk by itself once those logits would pass 64 MiB (large vocabularies), in chunks that fit it."""
    share_prompt_forward: bool = True
    """Run each group's prompt once and reuse its keys and values for the G completions, in generation's prefill and in scoring (the same samples, log-probs and gradients, fewer prompt forwards). On the model's own forward, scoring does not share under gradient_checkpointing or chunked scoring, whose passes take no cache."""
    fast_decoder: bool = True
    """Run a Llama-family decoder (Llama and SmolLM, Mistral without a sliding window, Qwen2, Qwen3; the built-in model is a Llama) through grpo_lm's own forward and decode loop, on the model's own parameters: the same maths, samples and gradients to float rounding, with fused matmuls, a complex-multiply rotary embedding and a preallocated KV cache. LoRA adapters without dropout run on it too. Other models, adapters with dropout, gradient_checkpointing and sharded engines use the model's own forward, and the log says which ran; generation_kwargs that only generate applies send sampling alone to generate, logged too. Held-out evaluation always uses model.generate."""

    bf16: bool = False
    """TRL's mixed precision: forwards run under bfloat16 autocast while the weights and optimizer stay in dtype (float32)."""

    # --- LoRA (peft) ---
    use_peft: bool = False
    """Train a LoRA adapter (peft) on the frozen model instead of all its weights; with beta > 0 the reference is the same model with the adapter switched off, so no copy is stored."""
    lora_r: int = 16
    """LoRA rank: the inner width of each adapter's low-rank update."""
    lora_alpha: int = 32
    """LoRA scaling numerator: each update is scaled by lora_alpha / lora_r."""
    lora_dropout: float = 0.05
    """Dropout on the adapter's input during training, in [0, 1). TRL's ModelConfig default; 0 (peft's LoraConfig default) lets the adapter train on fast_decoder."""
    lora_target_modules: list[str] = field(default_factory=list)
    """Module names that get an adapter (e.g. q_proj,v_proj); empty means peft's all-linear: every linear layer but the output head (for builtin:tiny, q/k/v/o_proj and gate/up/down_proj)."""
    merge_adapter_on_save: bool = True
    """With use_peft, write final/ as a full model with the adapter merged in, loadable by from_pretrained without peft; false writes only the adapter there. Checkpoints always hold only the adapter."""

    # --- optimisation ---
    learning_rate: float = 1e-6
    """AdamW peak learning rate (TRL's 1e-6; the built-in tasks' preset 1e-4)."""
    lr_scheduler_type: Literal["constant", "constant_with_warmup", "linear", "cosine"] = "linear"
    """Learning-rate schedule over max_steps optimizer steps (TRL's linear decay; the built-in tasks' preset constant_with_warmup)."""
    warmup_steps: float = 0
    """Optimizer updates of linear warm-up from 0 to learning_rate; a value in (0, 1) is a fraction of all updates, as in transformers 5."""
    warmup_ratio: float | None = None
    """Warm-up as a fraction of all optimizer updates (TRL's older name); replaces warmup_steps."""
    weight_decay: float = 0.0
    """AdamW decoupled weight decay."""
    adam_beta1: float = 0.9
    """AdamW's first-moment decay."""
    adam_beta2: float = 0.999
    """AdamW's second-moment decay."""
    adam_epsilon: float = 1e-8
    """AdamW's denominator epsilon."""
    max_grad_norm: float = 1.0
    """Clip the global gradient norm to this value; 0 turns clipping off."""
    max_nonfinite_steps: int = 3
    """Optimizer updates in a row with a NaN or inf loss or gradient before the run stops (its last checkpoint intact). Each such update is skipped, leaving the parameters unchanged, and counted in the nonfinite_skipped metric."""

    # --- training length ---
    max_steps: int = -1
    """Optimizer steps to train for, as TRL's (a generation round takes steps_per_generation / gradient_accumulation_steps x num_iterations of them; logging_steps, save_steps and eval_steps count them too); -1 (TRL's default) trains for num_train_epochs. The built-in tasks' preset: 800."""
    num_train_epochs: float = 3.0
    """Passes over the train prompts when max_steps is -1: max_steps becomes ceil(epochs x train prompts / prompts_per_step) rounds' optimizer steps. A max_steps you set overrides it, as in TRL."""
    max_completions: int = 0
    """Also stop once this many completions have been sampled, dropped ones included, at the end of that generation round; 0 = no limit. With dynamic_sampling it puts arms on the same budget of completions."""

    # --- outputs, evaluation and logging ---
    output_dir: str | None = None
    """Where the run writes metrics, plots, checkpoints and the final model; default runs/<task>-<date>-<time>."""
    eval_strategy: Literal["no", "steps", "epoch"] = "no"
    """TRL's: when to run the held-out evaluation during training: no (TRL's default), every eval_steps steps, or at each epoch's end. With steps or epoch it also runs before the first step and after the last. The built-in tasks' preset: steps."""
    eval_steps: int | float | None = None
    """With eval_strategy steps, evaluate every N steps; a value in (0, 1) is a fraction of max_steps; unset or 0 takes logging_steps, as in TRL. Ignored with eval_strategy no. The built-in tasks' preset: 100."""
    num_eval_prompts: int | None = None
    """Held-out prompts scored, greedily, at each evaluation (the first N of the held-out split); default 500. Given with eval_strategy no, it turns on the evaluation before the first step and after the last."""
    num_generations_eval: int | None = None
    """TRL's: also sample this many completions per held-out prompt at each evaluation, with the training sampling options, and log their rewards as eval/sampled/* (TRL's eval_reward, eval_rewards/<f>/mean, ...) beside the greedy scores; default none (greedy only)."""
    save_steps: int = 500
    """Save a checkpoint every N steps, at the end of the generation round that reaches it (and at the last step); 0 saves only the final model."""
    save_total_limit: int | None = None
    """Checkpoints kept; older ones are deleted. Null (TRL's default) keeps them all; the built-in tasks' preset keeps 2."""
    logging_steps: int = 10
    """Write a row to metrics.jsonl (and the tracker) every N steps, with each metric's mean over those steps; evaluation, checkpoint and last steps always write one (TRL's 10; the built-in tasks' preset 1)."""
    log_completions_steps: int = 100
    """Every N steps, append a sample of prompts, completions, rewards and advantages to completions.jsonl."""
    num_completions_to_log: int = 8
    """Completions written to completions.jsonl each time."""
    report_to: Literal["none", "tensorboard", "wandb", "trackio"] = "none"
    """Also send each metrics.jsonl row and each completions.jsonl sample (as a table) to this tracker: tensorboard writes output_dir/tensorboard, wandb output_dir/wandb (offline unless WANDB_MODE is set), trackio its own store (TRACKIO_DIR); from Python, a list of one tracker is taken too."""
    resume: bool = False
    """Continue the run in output_dir from its last checkpoint."""
    overwrite: bool = False
    """Replace a finished or partial run already in output_dir."""

    def __post_init__(self) -> None:
        normalise_trl_values(self)
        check_field_types(self)
        ModelConfig.__post_init__(self)
        TaskConfig.__post_init__(self)
        RewardConfig.__post_init__(self)
        SamplingConfig.__post_init__(self)
        check_batch_shape(self)  # before resolve_trl_names, which divides by both
        resolve_trl_names(self)
        resolve_trainer_options(self)
        check_grpo_options(self)
        object.__setattr__(self, "_resolved", {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self)})  # see apply_presets
        assert self.scale_rewards in SCALES and self.baseline in BASELINES

    @property
    def world_size(self) -> int:
        """Processes of the launch (torchrun's and accelerate's WORLD_SIZE), which TRL's per-device batch size multiplies."""
        return int(os.environ.get("WORLD_SIZE", "1"))

    def apply_presets(self) -> None:
        """The API's half of the preset rule: every option not passed by name takes its built-in task preset value, then the
        config is checked again (:func:`grpo_lm.presets.apply_task_presets`). The trainer calls it when the data is a built-in task."""
        apply_task_presets(self)

    @property
    def evaluates(self) -> bool:
        """Whether the run has held-out evaluations: eval_strategy asks for them, or num_eval_prompts is given (before and after)."""
        return self.eval_strategy != "no" or self.num_eval_prompts is not None

    @property
    def eval_size(self) -> int:
        """Held-out prompts scored at each evaluation."""
        return self.num_eval_prompts if self.num_eval_prompts is not None else DEFAULT_NUM_EVAL_PROMPTS

    def eval_interval(self) -> int:
        """eval_strategy steps' interval in steps: eval_steps, its fraction of max_steps, or logging_steps when unset or 0 (TRL's)."""
        if not self.eval_steps:
            return self.logging_steps
        if self.eval_steps < 1:
            return max(1, math.ceil(self.eval_steps * self.max_steps))
        return int(self.eval_steps)

    def resolve_max_steps(self, num_train_prompts: int) -> None:
        """max_steps from num_train_epochs when it is -1 (TRL's rule: a max_steps you set wins): ceil(epochs x prompts / prompts_per_step) rounds' steps."""
        assert self.prompts_per_step is not None
        if self.max_steps == -1:
            self.max_steps = max(1, math.ceil(self.num_train_epochs * num_train_prompts / self.prompts_per_step)) * self.steps_per_round

    @property
    def parts_per_round(self) -> int:
        """Optimizer steps of one pass over a generation round, each on that share of it (steps_per_generation / accumulation)."""
        return (self.steps_per_generation or self.gradient_accumulation_steps) // self.gradient_accumulation_steps

    @property
    def steps_per_round(self) -> int:
        """Optimizer steps one generation round is trained for: parts_per_round x num_iterations."""
        return self.parts_per_round * self.num_iterations

    def num_warmup_updates(self) -> int:
        """Warm-up in optimizer steps: warmup_steps, or its fraction of all max_steps."""
        if 0 < self.warmup_steps < 1:
            return math.ceil(self.warmup_steps * self.max_steps)
        return int(self.warmup_steps)

    @property
    def batch_size(self) -> int:
        """Completions per generation round, N * G."""
        assert self.prompts_per_step is not None
        return self.prompts_per_step * self.num_generations
