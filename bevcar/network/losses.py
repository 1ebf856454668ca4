"""BEVCar's training losses, as the official training script computes them.

* Vehicle (channel 7): BCE-with-logits, pos_weight 2.13 (configurable), mean over cells where valid = 1,
  scaled by 10 * exp(-ce_weight).
* Map (channels 0-6): alpha-balanced sigmoid focal loss (alpha 0.25, gamma 3), mean over
  (B, Z, X) per class then summed over the 7 classes, scaled by 20 * exp(-fc_map_weight).

The two task weights are learned and, as in the official code, **no regulariser** is added, so
their gradient always pushes them upwards; they only scale the loss.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from bevcontract import VEHICLE_CHANNEL

from bevcar.network.loss_weights import FOCAL_ALPHA, FOCAL_GAMMA, POS_WEIGHT, SIM_MAP_ALPHA, SIM_MAP_GAMMA

__all__ = ["FOCAL_ALPHA", "FOCAL_GAMMA", "POS_WEIGHT", "SIM_MAP_ALPHA", "SIM_MAP_GAMMA", "bevcar_loss"]


def _per_class(value: float | tuple[float, ...], name: str, logits: torch.Tensor) -> float | torch.Tensor:
    """A scalar, or K per-class values as a (1, K, 1, 1) tensor that broadcasts over (B, K, Z, X)."""
    if isinstance(value, (int, float)):
        return value
    if len(value) != logits.shape[1]:
        raise ValueError(f"{name} needs one value per class ({logits.shape[1]}), got {len(value)}")
    return torch.tensor(value, device=logits.device, dtype=logits.dtype).view(1, -1, 1, 1)


def sigmoid_focal_loss(
    logits: torch.Tensor, target: torch.Tensor, alpha: float | tuple[float, ...], gamma: float | tuple[float, ...]
) -> torch.Tensor:
    """Per-class focal loss, (B, K, Z, X) -> (K,): mean over batch and cells of each class.

    ``alpha``, ``gamma``: one value for all classes (official) or one per class (K values)."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t) ** _per_class(gamma, "gamma", logits)
    alpha = _per_class(alpha, "alpha", logits)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    return (alpha_t * loss).mean(dim=(0, 2, 3))


def bevcar_loss(
    logits: torch.Tensor,
    targets: dict[str, torch.Tensor],
    ce_weight: torch.Tensor,
    fc_map_weight: torch.Tensor,
    pos_weight: float = POS_WEIGHT,
    map_alpha: float | tuple[float, ...] = FOCAL_ALPHA,
    map_gamma: float | tuple[float, ...] = FOCAL_GAMMA,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its parts.

    Args:
        logits: (B, 8, Z, X) network output.
        targets: ``map`` (B, 7, Z, X), ``vehicle`` (B, 1, Z, X), ``valid`` (B, 1, Z, X), float.
        ce_weight, fc_map_weight: the model's learned 0-dim task weights.
        pos_weight: BCE weight of vehicle cells; the official 2.13 suits nuScenes' class balance.
            The simulator's scenes have fewer vehicle cells (~0.3 % of the grid): with 2.13 the
            tiny net did not fit vehicles on a fixed 4-frame batch in 40 steps (p on vehicle
            cells 0.10), with 10 it reached IoU 0.62, so the sim recipe trains with 10.
        map_alpha: focal alpha, official 0.25 for every class; the sim recipe uses SIM_MAP_ALPHA.
        map_gamma: focal gamma, official 3 for every class; the sim recipe uses SIM_MAP_GAMMA.
    """
    veh_logit = logits[:, VEHICLE_CHANNEL : VEHICLE_CHANNEL + 1]
    pw = torch.tensor(pos_weight, device=logits.device, dtype=logits.dtype)
    bce = F.binary_cross_entropy_with_logits(veh_logit, targets["vehicle"], pos_weight=pw, reduction="none")
    valid = targets["valid"]
    veh = (bce * valid).sum() / (1e-6 + valid.sum())
    focal = sigmoid_focal_loss(logits[:, :VEHICLE_CHANNEL], targets["map"], map_alpha, map_gamma).sum()
    veh_term = 10.0 * torch.exp(-ce_weight) * veh
    map_term = 20.0 * torch.exp(-fc_map_weight) * focal
    total = map_term + veh_term
    return total, {"loss": float(total.detach()), "vehicle_bce": float(veh.detach()), "map_focal": float(focal.detach())}
