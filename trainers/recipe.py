"""The paper's RL recipe (Sec. 2.3.5) as small pure functions, unit-tested on hand-made numbers.

- :func:`reject_group` / :func:`filter_groups` — DAPO dynamic sampling: a group of K rollouts is rejected
  when any rollout failed to complete or when all K terminal rewards fall on the same level.
- :func:`group_advantages` — ``A_i = r_i - mean_group(r)``, no standard-deviation normalisation (Dr. GRPO).
- :func:`clipped_token_objective` / :func:`dapo_loss` — DAPO's token-level clipped surrogate with
  clip-higher (``epsilon_low`` < ``epsilon_high``) and dual clip (the ratio capped at ``delta``),
  averaged over all action tokens of the batch.
- :func:`tis_weights` — truncated importance sampling: ``min(exp(logp_trainer - logp_sampler), C)`` per
  token, the correction for the rollout/trainer mismatch.

GRPO uses these functions for the filter (:mod:`trainers.rollouts`), the advantages and the TIS weights
(:mod:`trainers.grpo_trainer`), and TRL's
``GRPOTrainer`` loss (``loss_type="dapo"``, ``epsilon``, ``epsilon_high``, ``delta``) for the objective;
``tests/trainers/test_grpo.py`` checks that TRL's loss equals :func:`dapo_loss`. Only ``torch`` is imported.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from gizmo_gym.errors import GizmoError


class RecipeError(GizmoError, ValueError):
    """Inputs to a recipe function with inconsistent shapes or invalid hyperparameters."""


LEVEL_TOLERANCE = 1e-6
"""Two quantized rewards closer than this are on the same level (Eq. 7 takes values in steps of 1/8)."""


def reject_group(rewards: Sequence[float], completed: Sequence[bool]) -> str | None:
    """Why a group of rollouts of one prompt carries no ranking signal, or ``None`` to keep it.

    Args:
        rewards: the K terminal (quantized) rewards.
        completed: per rollout, whether the episode ended in the env (``stop``, an invalid action or the
            turn limit) rather than being cut by a token budget or an error.

    Returns:
        ``"incomplete"`` if any rollout did not complete, ``"same_level"`` if all rewards are on one level,
        otherwise ``None``.
    """
    if len(rewards) != len(completed) or len(rewards) == 0:
        raise RecipeError(f"a group needs as many rewards as completion flags (got {len(rewards)}, {len(completed)})")
    if not all(bool(c) for c in completed):
        return "incomplete"
    if max(rewards) - min(rewards) < LEVEL_TOLERANCE:
        return "same_level"
    return None


def filter_groups(rewards: Sequence[float], completed: Sequence[bool], group_size: int) -> tuple[list[int], dict]:
    """Apply :func:`reject_group` to consecutive groups of ``group_size`` rollouts.

    Args:
        rewards: rewards of ``n * group_size`` rollouts, each group contiguous.
        completed: completion flags in the same order.
        group_size: K.

    Returns:
        ``(kept, counts)``: the indices of the kept groups and ``{"incomplete": a, "same_level": b}``.
    """
    if group_size < 1 or len(rewards) % group_size or len(rewards) != len(completed):
        raise RecipeError(f"{len(rewards)} rewards / {len(completed)} flags do not split into groups of {group_size}")
    kept, counts = [], {"incomplete": 0, "same_level": 0}
    for g in range(len(rewards) // group_size):
        sl = slice(g * group_size, (g + 1) * group_size)
        why = reject_group(rewards[sl], completed[sl])
        if why is None:
            kept.append(g)
        else:
            counts[why] += 1
    return kept, counts


def group_advantages(rewards: torch.Tensor, group_size: int) -> torch.Tensor:
    """Group-relative advantages without std normalisation: ``r - mean(r over its group)``.

    Args:
        rewards: shape ``(n * group_size,)``, groups contiguous.
        group_size: K.

    Returns:
        Advantages of the same shape; each rollout's value is broadcast to all its action tokens by the loss.
    """
    rewards = torch.as_tensor(rewards, dtype=torch.float32)
    if rewards.ndim != 1 or group_size < 1 or rewards.numel() % group_size:
        raise RecipeError(f"rewards of shape {tuple(rewards.shape)} do not split into groups of {group_size}")
    grouped = rewards.view(-1, group_size)
    return (grouped - grouped.mean(dim=1, keepdim=True)).reshape(-1)


def clipped_token_objective(ratio: torch.Tensor, advantages: torch.Tensor, epsilon_low: float, epsilon_high: float,
                            delta: float | None) -> torch.Tensor:
    """Per-token DAPO surrogate (to be maximised): ``min(min(ρ, δ)·A, clip(ρ, 1-ε_low, 1+ε_high)·A)``.

    For ``A > 0`` this is PPO's clip with the higher upper bound (clip-higher); for ``A < 0`` the ratio
    cap ``δ`` bounds the term at ``δ·A`` however large ``ρ`` grows (dual clip).

    Args:
        ratio: ``ρ = π_θ / π_old`` per token.
        advantages: broadcastable to ``ratio`` (e.g. ``(B, 1)`` per sequence).
        epsilon_low: lower clip range ε_low (0.2).
        epsilon_high: upper clip range ε_high (0.28).
        delta: dual-clip cap (> 1 + ε_high), or ``None`` for no dual clip.
    """
    if epsilon_low < 0 or epsilon_high < 0:
        raise RecipeError("clip ranges must be non-negative")
    if delta is not None and delta <= 1 + epsilon_high:
        raise RecipeError(f"delta = {delta} must exceed 1 + epsilon_high = {1 + epsilon_high}")
    clipped = torch.clamp(ratio, 1 - epsilon_low, 1 + epsilon_high)
    capped = ratio if delta is None else torch.clamp(ratio, max=delta)
    return torch.minimum(capped * advantages, clipped * advantages)


def dapo_loss(logps: torch.Tensor, old_logps: torch.Tensor, advantages: torch.Tensor, mask: torch.Tensor,
              epsilon_low: float = 0.2, epsilon_high: float = 0.28, delta: float | None = 3.0,
              token_weights: torch.Tensor | None = None) -> torch.Tensor:
    """DAPO token-level loss: minus the surrogate summed over every action token of the batch / their count.

    Args:
        logps: ``(B, T)`` log-probs of the sampled tokens under the current policy.
        old_logps: ``(B, T)`` log-probs under the policy that collected the batch.
        advantages: ``(B,)`` per-rollout advantages (broadcast to its tokens).
        mask: ``(B, T)``, 1 on action tokens, 0 on prompt/env/padding tokens.
        epsilon_low: see :func:`clipped_token_objective`.
        epsilon_high: see :func:`clipped_token_objective`.
        delta: see :func:`clipped_token_objective`.
        token_weights: optional ``(B, T)`` non-negative weights (the TIS weights).

    Returns:
        A scalar loss.
    """
    if logps.shape != old_logps.shape or logps.shape != mask.shape or advantages.shape != logps.shape[:1]:
        raise RecipeError(f"shapes disagree: logps {tuple(logps.shape)}, old {tuple(old_logps.shape)}, "
                          f"mask {tuple(mask.shape)}, advantages {tuple(advantages.shape)}")
    ratio = torch.exp(logps - old_logps)
    per_token = -clipped_token_objective(ratio, advantages[:, None], epsilon_low, epsilon_high, delta)
    if token_weights is not None:
        per_token = per_token * token_weights
    mask = mask.to(per_token.dtype)
    return (per_token * mask).sum() / mask.sum().clamp(min=1.0)


def tis_weights(trainer_logps: torch.Tensor, sampler_logps: torch.Tensor, mask: torch.Tensor,
                clip_max: float = 2.0) -> torch.Tensor:
    """Truncated importance-sampling weights ``min(exp(logp_trainer - logp_sampler), clip_max)`` per token.

    The sampler (vLLM, or ``generate`` with its own numerics) and the trainer's forward give slightly
    different probabilities for the same tokens; the weight reweights each token's loss towards the
    trainer's distribution, truncated at ``clip_max`` to bound the variance.

    Args:
        trainer_logps: ``(B, T)`` log-probs of the collecting policy, recomputed by the trainer's forward.
        sampler_logps: ``(B, T)`` log-probs recorded by the sampler when it drew the tokens.
        mask: ``(B, T)``; positions outside it (and NaN sampler log-probs) get weight 1.
        clip_max: truncation C (> 0).

    Returns:
        ``(B, T)`` detached weights.
    """
    if trainer_logps.shape != sampler_logps.shape or trainer_logps.shape != mask.shape:
        raise RecipeError("trainer log-probs, sampler log-probs and mask must have one shape")
    if clip_max <= 0:
        raise RecipeError(f"clip_max must be positive, got {clip_max}")
    diff = torch.nan_to_num((trainer_logps - sampler_logps).detach() * mask, nan=0.0)
    return torch.clamp(torch.exp(diff), max=clip_max)
