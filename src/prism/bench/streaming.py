"""Per-step streaming cost of any registered policy, measured the honest way.

``streaming_cost`` really runs ``n_steps`` steps of random observations through
``select_action`` (no shortcut: recurrent states, segment memories and rolling caches all
reach the size they have after n steps), then times ``timed_steps`` more. Use it for the
architectures whose state cannot be prefilled by copying keys/values.
"""

from __future__ import annotations

import time
from typing import Any

import torch

from ..policies.base import Policy


def random_observation(policy: Policy, batch_size: int = 1, generator: torch.Generator | None = None) -> dict[str, Any]:
    """One step's observation shaped for ``policy``'s config, including any extra keys it declares."""
    cfg = policy.config
    device = next(policy.parameters()).device

    def rand(*shape):
        return torch.randn(*shape, generator=generator).to(device)

    obs: dict[str, Any] = {"observation.state": rand(batch_size, cfg.state_dim),
                           "action": rand(batch_size, cfg.action_dim)}
    if cfg.use_language:
        obs["task"] = rand(batch_size, cfg.text_dim)
    for cam in cfg.cameras:
        if cfg.vision_encoder is None:
            obs[f"observation.features.{cam}"] = rand(batch_size, cfg.tokens_per_camera, cfg.feature_dim)
        else:
            obs[f"observation.images.{cam}"] = torch.randint(0, 256, (batch_size, 3, cfg.image_size, cfg.image_size),
                                                             dtype=torch.uint8, generator=generator).to(device)
    for key, shape in policy.extra_observation_shapes().items():
        obs[key] = torch.rand(batch_size, *shape, generator=generator).to(device)
    return obs


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def streaming_cost(policy: Policy, n_steps: int, timed_steps: int = 5, batch_size: int = 1,
                   seed: int = 0) -> dict[str, float | int]:
    """Fill the streaming state with ``n_steps`` real steps, then time ``timed_steps`` more.

    Returns ``seconds_per_step`` (mean over the timed steps), ``state_bytes`` (the state after
    the timed steps, i.e. after n_steps + timed_steps steps) and the step counts.
    """
    if not isinstance(n_steps, int) or n_steps < 0:
        raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    if not isinstance(timed_steps, int) or timed_steps < 1:
        raise ValueError(f"timed_steps must be an integer >= 1, got {timed_steps!r}")
    device = next(policy.parameters()).device
    gen = torch.Generator().manual_seed(seed)
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            policy.reset(batch_size)
            for _ in range(n_steps):
                policy.select_action(random_observation(policy, batch_size, gen))
            obs = [random_observation(policy, batch_size, gen) for _ in range(timed_steps)]
            _sync(device)
            start = time.perf_counter()
            for o in obs:
                policy.select_action(o)
            _sync(device)
            seconds = (time.perf_counter() - start) / timed_steps
        return {"seconds_per_step": seconds, "state_bytes": int(policy.memory_bytes),
                "filled_steps": n_steps, "timed_steps": timed_steps, "batch_size": batch_size}
    finally:
        policy.train(was_training)
