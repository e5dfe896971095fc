"""grpo-lm's objective variants against TRL 1.20's own code, on one synthetic batch: the loss and its gradient for each new
loss type, delta, top_entropy_quantile, the entropy bonus and the off-policy mask.

TRL's ``GRPOTrainer._compute_loss`` runs bound to a minimal object carrying the attributes it reads, with
``_get_per_token_logps_and_entropies`` patched to return the batch's tensors, so its loss is computed by TRL's code and not a
copy. Off-policy ``old_per_token_logps`` are given, since at mu = 1 the ratio is 1. One process, one accumulation step and
one micro-batch: there TRL's local and global normalisers are the whole batch's, as ours are.
"""

from __future__ import annotations

import types

import pytest
import torch

from grpo_lm.loss_variants import entropy_bonus, entropy_threshold, high_entropy_mask
from grpo_lm.losses import policy_loss

trl_trainer = pytest.importorskip("trl.trainer.grpo_trainer")
pytestmark = pytest.mark.slow

B, T, V = 6, 5, 7


class OneProcess:
    """What _compute_loss asks of an accelerate Accelerator, for one process."""

    num_processes = 1
    sync_gradients = True

    def gather(self, t: torch.Tensor) -> torch.Tensor:
        return t

    def reduce(self, t: torch.Tensor, reduction: str = "sum") -> torch.Tensor:
        return t

    def pad_across_processes(self, t: torch.Tensor, dim: int = 0, pad_index: float = 0) -> torch.Tensor:
        return t


def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, T)
    mask[1, 3:] = 0
    mask[4, 1:] = 0
    return {
        "logits": torch.randn(B, T, V, generator=g) * 1.5,
        "ids": torch.randint(0, V, (B, T), generator=g),
        "mask": mask,
        "old_shift": torch.randn(B, T, generator=g) * 0.3,  # old = logp - shift: ratios e^shift, some past the clips
        "ref_shift": torch.randn(B, T, generator=g) * 0.2,
        "advantages": torch.tensor([1.5, -0.7, 0.0, -1.2, 0.9, -0.4]),
    }


def scores(logits: torch.Tensor, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    logp_all = torch.log_softmax(logits, -1)
    return logp_all.gather(-1, ids[..., None]).squeeze(-1), -(logp_all.exp() * logp_all).sum(-1)


def trl_loss_and_grad(data: dict[str, torch.Tensor], loss_type: str, beta: float = 0.0, **args) -> tuple[float, torch.Tensor]:
    logits = data["logits"].clone().requires_grad_(True)
    logp, entropy = scores(logits, data["ids"])
    old = (logp - data["old_shift"]).detach()
    mask = data["mask"]
    opts = dict(delta=None, sapo_temperature_pos=1.0, sapo_temperature_neg=1.05, vespo_k_pos=2.0, vespo_lambda_pos=3.0, vespo_k_neg=3.0,
                vespo_lambda_neg=2.0, use_bias_correction_kl=True, entropy_target=0.2, entropy_coef_delta=0.005, entropy_coef_min=0.0,
                entropy_coef_max=1.0, steps_per_generation=1)
    opts.update({k: v for k, v in args.items() if k in opts})
    entropy_coef = args.get("entropy_coef", 0.0)
    epsilon_high = args.get("epsilon_high", 0.2)
    fake = types.SimpleNamespace(
        args=types.SimpleNamespace(**opts), accelerator=OneProcess(), model=types.SimpleNamespace(training=True),
        aux_loss_enabled=False, top_entropy_quantile=args.get("top_entropy_quantile", 1.0), use_vllm=False,
        vllm_importance_sampling_correction=False, off_policy_mask_threshold=args.get("off_policy_mask_threshold"),
        importance_sampling_level=args.get("importance_sampling_level", "token"), beta=beta, loss_type=loss_type,
        epsilon_low=0.2, epsilon_high=epsilon_high, current_gradient_accumulation_steps=1, max_completion_length=T,
        _entropy_bonus_enabled=entropy_coef != 0.0, entropy_coef=entropy_coef, use_adaptive_entropy=False,
        _last_world_entropy=float("inf"), _entropy_window_stats=None,
        _metrics={"train": __import__("collections").defaultdict(list)},
        _get_per_token_logps_and_entropies=lambda *a, **k: (logp, entropy, None),
        get_off_policy_mask=trl_trainer.GRPOTrainer.get_off_policy_mask, get_gamma_weights=trl_trainer.GRPOTrainer.get_gamma_weights,
    )
    fake.get_high_entropy_mask = types.MethodType(trl_trainer.GRPOTrainer.get_high_entropy_mask, fake)
    inputs = {"prompt_ids": torch.zeros(B, 1, dtype=torch.long), "prompt_mask": torch.ones(B, 1), "completion_ids": data["ids"],
              "completion_mask": mask, "advantages": data["advantages"], "old_per_token_logps": old,
              "num_items_in_batch": mask.sum(), "ref_per_token_logps": (logp - data["ref_shift"]).detach()}
    loss = trl_trainer.GRPOTrainer._compute_loss(fake, None, inputs)
    grad, = torch.autograd.grad(loss, logits)
    return float(loss), grad


def our_loss_and_grad(data: dict[str, torch.Tensor], loss_type: str, beta: float = 0.0, **args) -> tuple[float, torch.Tensor]:
    logits = data["logits"].clone().requires_grad_(True)
    logp, entropy = scores(logits, data["ids"])
    old = (logp - data["old_shift"]).detach()
    mask = data["mask"]
    keep = None
    if args.get("top_entropy_quantile", 1.0) < 1:
        keep = high_entropy_mask(entropy.detach(), mask, entropy_threshold(entropy.detach()[mask.bool()], 1 - args["top_entropy_quantile"]))
    out = policy_loss(logp, old, data["advantages"], mask, loss_type=loss_type, epsilon=0.2, epsilon_high=args.get("epsilon_high", 0.2),
                      importance_sampling_level=args.get("importance_sampling_level", "token"), beta=beta,
                      ref_logp=(logp - data["ref_shift"]).detach(), max_completion_length=T, num_sequences=B, num_tokens=float(mask.sum()),
                      bias_correction_kl=True, delta=args.get("delta"), off_policy_threshold=args.get("off_policy_mask_threshold"),
                      entropy_mask=keep)
    loss = out.loss
    if args.get("entropy_coef", 0.0):
        acting = mask if keep is None else mask * keep
        loss = loss - args["entropy_coef"] * entropy_bonus(entropy, acting, float(acting.sum()))
    grad, = torch.autograd.grad(loss, logits)
    return float(loss), grad


CASES = [
    ("bnpo", {}),
    ("cispo", {"epsilon_high": 1.1}),  # a cap inside the batch's ratios, so some are capped
    ("sapo", {}),
    ("luspo", {"importance_sampling_level": "sequence"}),
    ("luspo", {}),
    ("vespo", {}),
    ("dapo", {"delta": 1.25}),
    ("grpo", {"delta": 1.25, "beta": 0.04}),
    ("dapo", {"top_entropy_quantile": 0.4}),
    ("grpo", {"entropy_coef": 0.05}),
    ("sapo", {"entropy_coef": 0.05, "top_entropy_quantile": 0.5}),
    ("dapo", {"off_policy_mask_threshold": 0.05}),
    ("vespo", {"off_policy_mask_threshold": 0.05, "top_entropy_quantile": 0.6}),
]


@pytest.mark.parametrize("loss_type, args", CASES)
def test_loss_and_gradient_match_trls_compute_loss(loss_type, args):
    data, args = batch(), dict(args)
    beta = args.pop("beta", 0.0)
    theirs, g_theirs = trl_loss_and_grad(data, loss_type, beta, **args)
    ours, g_ours = our_loss_and_grad(data, loss_type, beta, **args)
    assert ours == pytest.approx(theirs, rel=1e-5, abs=1e-7)
    assert torch.allclose(g_ours, g_theirs, rtol=1e-5, atol=1e-7)
    assert g_ours.abs().sum() > 0


def test_the_batch_reaches_every_branch():
    """The synthetic batch exercises what the cases compare: ratios past both clips and delta, dropped sequences."""
    data = batch()
    ratio = data["old_shift"].exp()[data["mask"].bool()]
    assert (ratio > 1.25).any() and (ratio < 0.8).any() and (ratio > 1.1).any()
    logp, _ = scores(data["logits"], data["ids"])
    keep = trl_trainer.GRPOTrainer.get_off_policy_mask(data["advantages"][:, None], logp, logp - data["old_shift"], data["mask"], 0.05)
    assert 0 < keep.sum() < B
