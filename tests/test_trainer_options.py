"""transformers' run options under TRL's names (grpo_lm/trainer_config.py), and the TRL options grpo-lm does not take:
each has its reason, and only those that cannot change a run are accepted at any value."""

from __future__ import annotations

import math

import pytest
import torch
from support import OLD_DEFAULTS, quiet

from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm.preparation import disable_dropout
from grpo_lm.lm.trainer import GRPOTrainer
from grpo_lm.lm.update import build_optimizer, make_optimizer
from grpo_lm.trl_options import CANNOT_RUN_HERE, NO_EFFECT, NOT_IMPLEMENTED, UNIMPLEMENTED, changes_nothing


def test_every_option_not_taken_has_one_reason():
    groups = [set(CANNOT_RUN_HERE), set(NOT_IMPLEMENTED), set(NO_EFFECT)]
    assert set().union(*groups) == set(UNIMPLEMENTED) and sum(map(len, groups)) == len(UNIMPLEMENTED)
    assert all(len(reason) > 20 for group in (CANNOT_RUN_HERE, NOT_IMPLEMENTED, NO_EFFECT) for reason in group.values())
    assert {"use_vllm", "use_liger_kernel", "deepspeed", "push_to_hub"} <= set(CANNOT_RUN_HERE)


def test_an_option_with_no_effect_is_accepted_at_any_value_and_the_others_only_at_trls_default():
    assert changes_nothing("dataloader_num_workers", 8) and changes_nothing("do_train", True)
    GRPOConfig(dataloader_num_workers=8, do_eval=True, label_smoothing_factor=0.1)
    with pytest.raises(ConfigError, match=r"^use_vllm: .*\(vLLM is a CUDA inference server.*accepted only at TRL's default, False\)$"):
        GRPOConfig(use_vllm=True)
    with pytest.raises(ConfigError, match=r"^torch_compile: .*not implemented"):
        GRPOConfig(torch_compile=True)
    GRPOConfig(use_vllm=False, torch_compile=False)


def params() -> list[torch.nn.Parameter]:
    return [torch.nn.Parameter(torch.ones(3))]


def test_optim_builds_transformers_named_optimizers_with_optim_args():
    sgd = make_optimizer(GRPOConfig(optim="sgd", optim_args="momentum=0.9,nesterov=True", learning_rate=0.1), params(), fused=True)
    assert type(sgd) is torch.optim.SGD and sgd.defaults["momentum"] == 0.9 and sgd.defaults["nesterov"] is True
    assert make_optimizer(GRPOConfig(), params(), fused=True).defaults["fused"] is True  # adamw_torch_fused, TRL's default
    assert not make_optimizer(GRPOConfig(optim="adamw_torch"), params(), fused=True).defaults["fused"]
    assert type(make_optimizer(GRPOConfig(optim="adafactor"), params(), fused=True)).__name__ == "Adafactor"
    # One SGD step, by hand: p - lr * grad = 1 - 0.1 * 2.
    p = params()
    opt = make_optimizer(GRPOConfig(optim="sgd", learning_rate=0.1), p, fused=False)
    (p[0] ** 2).sum().backward()
    opt.step()
    assert torch.allclose(p[0].detach(), torch.full((3,), 0.8))


@pytest.mark.parametrize("kw, message", [
    (dict(optim="lion"), "optim: 'lion' is not built here; choose adamw_torch_fused"),
    (dict(optim_args="momentum"), "optim_args: expected key=value pairs"),
    (dict(optim_args="momentum=0.9"), "optim_args: AdamW takes adam_beta1"),
    (dict(max_tool_calling_iterations=-1), "max_tool_calling_iterations: must be >= 0"),
])
def test_bad_trainer_options_are_one_line(kw, message):
    with pytest.raises(ConfigError, match=message):
        GRPOConfig(**kw)


def test_an_optimizer_or_schedule_that_refuses_its_arguments_is_one_line():
    with pytest.raises(ConfigError, match="optim_args: sgd does not take them"):
        make_optimizer(GRPOConfig(optim="sgd", optim_args="betas=2"), params(), fused=False)
    with pytest.raises(ConfigError, match="lr_scheduler_kwargs: linear does not take them"):
        build_optimizer(GRPOConfig(max_steps=4, lr_scheduler_kwargs={"num_cycles": 1}), torch.nn.Linear(1, 1), fused=False)


def test_lr_scheduler_kwargs_reach_the_schedule():
    # transformers' cosine: lr x 0.5 (1 + cos(2 pi num_cycles progress)); one whole cycle is back at the peak at the end.
    cfg = GRPOConfig(max_steps=4, lr_scheduler_type="cosine", learning_rate=1.0, lr_scheduler_kwargs={"num_cycles": 1.0})
    optimizer, scheduler = build_optimizer(cfg, torch.nn.Linear(1, 1), fused=False)
    lrs = []
    for _ in range(4):
        lrs.append(scheduler.get_last_lr()[0])
        optimizer.step()
        scheduler.step()
    assert lrs == pytest.approx([0.5 * (1 + math.cos(2 * math.pi * k / 4)) for k in range(4)])  # 1, 0.5, 0, 0.5


def test_save_strategy_no_and_max_tool_calling_iterations_set_ours():
    assert GRPOConfig(save_strategy="no", save_steps=7).save_steps == 0  # TRL: no saves, whatever save_steps says
    assert GRPOConfig(max_tool_calling_iterations=2).max_turns == 3 and GRPOConfig(max_tool_calling_iterations=0).max_turns == 1


def test_disable_dropout_zeroes_every_dropout_module():
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout(0.3), torch.nn.Sequential(torch.nn.Dropout(0.1)))
    disable_dropout(model)
    assert [m.p for m in model.modules() if isinstance(m, torch.nn.Dropout)] == [0.0, 0.0]
    model.train()
    assert torch.equal(model(torch.ones(4, 2)), model(torch.ones(4, 2)))


def test_logging_first_step_disable_tqdm_and_full_determinism_in_a_run(tiny_model_dir, sevens_jsonl, tmp_path, capsys):
    def zero(completions, **kwargs):
        return [0.0] * len(completions)

    args = GRPOConfig(**{**OLD_DEFAULTS, **dict(dataset_name=str(sevens_jsonl), output_dir=str(tmp_path / "run"), num_generations=2,
                                                 prompts_per_step=2, max_completion_length=2, max_steps=3, logging_steps=10, save_steps=0,
                                                 logging_first_step=True, disable_tqdm=True, full_determinism=True)})
    try:
        run = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=zero, args=args, log=quiet)
        assert torch.are_deterministic_algorithms_enabled()
        run.train()
    finally:
        torch.use_deterministic_algorithms(False)
    assert [row["step"] for row in run.state.log_history] == [1, 3]  # step 1, then the last step (logging_steps 10)
    assert "grpo:" not in capsys.readouterr().err  # no progress bar


def test_docs_trl_lists_every_option_not_taken_with_its_reason():
    from pathlib import Path

    text = (Path(__file__).parent.parent / "docs" / "trl.md").read_text()
    section = text[text.index("## Options grpo-lm does not take"):text.index("## Differences at equal settings")]
    for group in (CANNOT_RUN_HERE, NOT_IMPLEMENTED, NO_EFFECT):
        for name, reason in group.items():
            assert f"`{name}`" in section and reason.removeprefix("not implemented: ") in section, name
