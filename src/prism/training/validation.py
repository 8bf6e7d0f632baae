"""A held-out validation loss: which demonstrations are held out, and the loss on them.

``data.val_demos = k`` holds k demonstrations out of training. They are spread evenly through
the file (collection order), not drawn at random, so every training seed of a run trains on the
same demos and validates on the same ones: seeds stay comparable. The trainer computes the mean
behaviour-cloning loss over every window of those demos every ``train.val_every`` steps and keeps
the weights with the lowest one as ``policy_best_val/``.

A low validation loss is not a high closed-loop success rate (README, "Does the held-out loss
pick the policy?": it marked the best training length, not the best training seed); the loss says
whether the policy fits unseen demonstrations of the task.
"""

from __future__ import annotations

import contextlib
from typing import Any, Mapping

import torch
from torch.utils.data import DataLoader, Subset


def held_out_demos(demo_keys: list[str], count: int) -> list[str]:
    """``count`` of ``demo_keys`` spread evenly through the list (the middle of each of ``count``
    equal parts), in the list's order."""
    n = len(demo_keys)
    if not 0 <= count < n:
        raise ValueError(f"cannot hold out {count} of {n} demonstrations for validation: at least one must "
                         f"stay for training (data.val_demos must be below {n})")
    return [demo_keys[int((i + 0.5) * n / count)] for i in range(count)]


def supervised_timesteps(batch: Mapping[str, Any]) -> int:
    """Steps of the batch whose chunk is supervised (not start padding)."""
    pad = batch.get("observation.state_is_pad")
    if isinstance(pad, torch.Tensor):
        return int((~pad.bool()).sum())
    state = batch["observation.state"]
    return int(state.shape[0] * state.shape[1])


def supervised_targets(batch: Mapping[str, Any]) -> int:
    """Supervised action-chunk entries of the batch (the denominator of the policies' mean loss),
    so a mean weighted by it does not depend on how the windows were batched."""
    pad = batch.get("action_is_pad")
    if not isinstance(pad, torch.Tensor):
        return supervised_timesteps(batch) * int(batch["action"].shape[2])
    valid = ~pad.bool()
    context = batch.get("action_is_context")
    if isinstance(context, torch.Tensor):
        valid = valid & ~context.bool()
    state_pad = batch.get("observation.state_is_pad")
    if isinstance(state_pad, torch.Tensor):
        valid = valid & ~state_pad.bool()[..., None]
    return int(valid.sum())


@torch.no_grad()
def validation_metrics(model: torch.nn.Module, dataset, batch_size: int, device: torch.device | str = "cpu",
                       autocast: contextlib.AbstractContextManager | None = None, rank: int = 0,
                       world_size: int = 1, num_workers: int = 0) -> tuple[dict[str, float], int]:
    """Sums of the model's metrics over this rank's share of ``dataset`` (windows rank, rank +
    world_size, ...), each weighted by the batch's supervised action targets, and that count.
    Divide the (all-reduced) sums by the (all-reduced) count for the means.

    Eval mode, no augmentation; the global RNG is forked and seeded so a policy that draws
    random numbers in its loss gives the same value every time and training's RNG stream is
    untouched (resume stays exact)."""
    device = torch.device(device)
    was_training = model.training
    model.eval()
    indices = list(range(rank, len(dataset), world_size))
    loader = DataLoader(Subset(dataset, indices), batch_size=batch_size, shuffle=False, num_workers=num_workers)
    sums: dict[str, float] = {}
    steps = 0
    cuda = [device.index if device.index is not None else 0] if device.type == "cuda" else []
    try:
        with torch.random.fork_rng(devices=cuda):
            torch.manual_seed(0)
            for batch in loader:
                batch = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
                n = supervised_targets(batch)
                with autocast if autocast is not None else contextlib.nullcontext():
                    _, metrics = model(batch)
                for k, v in metrics.items():
                    sums[k] = sums.get(k, 0.0) + float(v) * n
                steps += n
    finally:
        model.train(was_training)
    return sums, steps


def validation_loss(policy: torch.nn.Module, dataset, batch_size: int = 64, device: str = "cpu") -> dict[str, float]:
    """Mean metrics of ``policy`` on every window of ``dataset`` (one process), e.g. a trained
    policy on a separately collected file: ``{"loss": ..., ...}``."""
    sums, steps = validation_metrics(policy, dataset, batch_size, device)
    if steps == 0:
        raise ValueError("the validation data has no supervised action targets")
    return {k: v / steps for k, v in sums.items()}
