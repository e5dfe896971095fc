"""``grpo-lm train``'s options for TRL 1.20's objective variants (:mod:`grpo_lm.loss_variants`): the loss types' own
parameters, two-sided clipping, the off-policy and high-entropy masks, the entropy bonus and its adaptive control, and
TR-DPO's reference sync. Names and defaults are TRL's; :class:`grpo_lm.config.GRPOConfig` takes them from this base, and
:func:`grpo_lm.config_checks.check_objective_options` holds their ranges and rules.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ObjectiveConfig:
    """The objective variants' options."""

    # --- algorithm: TRL's loss variants, masks and entropy bonus ---
    delta: float | None = None
    """Two-sided clipping (INTELLECT-2): cap the unclipped ratio at delta, which must exceed 1 + epsilon_high; clipped-surrogate loss types only (grpo, dapo, dr_grpo, bnpo, luspo). Null: off."""
    sapo_temperature_neg: float = 1.05
    """SAPO's gate temperature for tokens whose advantage is <= 0 (loss_type sapo)."""
    sapo_temperature_pos: float = 1.0
    """SAPO's gate temperature for tokens whose advantage is > 0 (loss_type sapo)."""
    vespo_k_pos: float = 2.0
    """VESPO's gamma-weight power k for sequences with advantage >= 0 (loss_type vespo)."""
    vespo_lambda_pos: float = 3.0
    """VESPO's gamma-weight decay lambda for sequences with advantage >= 0 (loss_type vespo)."""
    vespo_k_neg: float = 3.0
    """VESPO's gamma-weight power k for sequences with advantage < 0 (loss_type vespo)."""
    vespo_lambda_neg: float = 2.0
    """VESPO's gamma-weight decay lambda for sequences with advantage < 0 (loss_type vespo)."""
    off_policy_mask_threshold: float | None = None
    """DeepSeek-V3.2's off-policy mask: a sequence with negative advantage whose mean token KL(old || new) exceeds this gets no policy gradient (on-policy, num_iterations 1, it keeps all). Null: off."""
    top_entropy_quantile: float = 1.0
    """rho of Beyond the 80/20 Rule, in (0, 1]: only completion tokens at or above the (1 - rho) entropy quantile of the step's batch get policy gradient (costs a scoring pass per update); 1 keeps all."""
    entropy_coef: float = 0.0
    """Entropy bonus: the loss subtracts entropy_coef x the mean per-token entropy (over the tokens the policy term acts on); with use_adaptive_entropy, the starting coefficient."""
    use_adaptive_entropy: bool = False
    """Skywork-OR1's adaptive entropy control (as TRL): after each update the coefficient moves by entropy_coef_delta, up when that update's entropy was <= entropy_target, down otherwise, and the bonus applies only while it is <= entropy_target."""
    entropy_coef_min: float = 0.0
    """Lower bound of the adaptive entropy coefficient."""
    entropy_coef_max: float = 1.0
    """Upper bound of the adaptive entropy coefficient."""
    entropy_coef_delta: float = 0.005
    """Step of the adaptive entropy coefficient per optimizer update."""
    entropy_target: float = 0.2
    """Target mean per-token entropy (nats) of adaptive entropy control; the built-in model's is about 1-3, real LMs' 2-10."""
    sync_ref_model: bool = False
    """TR-DPO: every ref_model_sync_steps optimizer updates the reference becomes ref_model_mixup_alpha x policy + (1 - alpha) x reference. Needs beta > 0; not with use_peft or fsdp. Checkpoints then hold the reference too."""
    ref_model_mixup_alpha: float = 0.6
    """TR-DPO's alpha, in [0, 1]: the policy's share of the synced reference."""
    ref_model_sync_steps: int = 512
    """TR-DPO's tau: optimizer updates between reference syncs."""
