"""What acts in a closed-loop rollout: a trained policy (streaming), an ensemble of policies, or the
task's scripted expert.

All go through the same runner, so a rollout of the expert checks the evaluator itself.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ..nn.attention import Attention


def mean_gate(policy: torch.nn.Module) -> torch.Tensor | None:
    """(B,) mean post-attention gate value over every gated attention layer's last call."""
    vals = [m.last_gate.float().mean(-1) for m in policy.modules() if isinstance(m, Attention) and m.last_gate is not None]
    if not vals:
        return None
    return torch.stack(vals).mean(0)


def _check_stride(policy, memory_stride: int) -> None:
    if memory_stride > policy.config.chunk_size:
        raise ValueError(f"memory_stride ({memory_stride}) exceeds the policy's chunk_size "
                         f"({policy.config.chunk_size}): a chunk must cover the steps between calls")


def _replica(policy):
    """Another streaming copy of ``policy``: its own episode state, the same parameters and buffers."""
    if not isinstance(policy, torch.nn.Module):
        return copy.deepcopy(policy)
    shared = {id(t): t for t in (*policy.parameters(), *policy.buffers())}
    return copy.deepcopy(policy, shared)


class PolicyAgent:
    """Streams a policy: one ``select_action`` every ``memory_stride`` control steps.

    ``adapter`` turns a list of env observations into the policy's per-step inputs
    (``observation.state``, ``observation.features.<cam>`` or images, ``task``), exactly as the
    training data was built. The first action of each executed chunk is fed back as
    ``obs["action"]`` at the next call (the action executed at the previous memory step).

    Each environment is run through the policy on its own (a batch of one; environments after the
    first get a copy sharing the weights), so a trial's actions do not depend on how many
    environments run beside it: the float arithmetic of a batch differs with its size, and in
    closed loop that is enough to flip a marginal trial. ``batched=True`` runs all environments as
    one batch instead (faster on a GPU with many environments; a trial's outcome then depends on
    ``--num-envs``). Finished environments (``None`` observations) are skipped.

    ``temporal_ensemble=m`` (ACT's temporal ensembling) executes, at each step, a weighted mean of
    every prediction made for it: with chunk_size H and stride s, up to H // s overlapping chunks,
    weighted ``exp(-m * i)`` with i = 0 the oldest (m = 0: a plain mean; m > 0 trusts the older
    plan more). ``None`` executes each new chunk's first ``s`` actions as predicted.
    """

    kind = "policy"

    def __init__(self, policy, adapter: Callable[[Sequence[dict]], dict], memory_stride: int = 1,
                 device: str | torch.device = "cpu", temporal_ensemble: float | None = None,
                 batched: bool = False):
        self.policy = policy.eval().to(device)
        self.adapter = adapter
        self.stride = memory_stride
        self.device = torch.device(device)
        self.batched = batched
        _check_stride(policy, memory_stride)
        if temporal_ensemble is not None and not math.isfinite(temporal_ensemble):
            raise ValueError(f"temporal_ensemble must be a finite number or None, got {temporal_ensemble}")
        self.temporal_ensemble = temporal_ensemble
        self.members = [(self.policy, adapter)]
        self._streams: list[list] = []  # per member: one streaming policy per environment ([the policy] if batched)
        self._prev: torch.Tensor | None = None
        self._pending: list[torch.Tensor] = []  # earlier chunks' predictions for the coming steps, oldest first
        self.gate_trace: list[np.ndarray] = []

    def reset(self, num_envs: int) -> None:
        if len(self._streams) != len(self.members):
            self._streams = [[policy] for policy, _ in self.members]  # env 0 streams the policy itself
        for (policy, _), streams in zip(self.members, self._streams):
            if self.batched:
                policy.reset(num_envs)
                continue
            streams += [_replica(policy) for _ in range(num_envs - len(streams))]
            for stream in streams[:num_envs]:
                stream.reset(1)
        self._prev = None
        self._pending = []
        self.gate_trace = []

    def _inputs(self, adapter, obs: Sequence[dict]) -> dict:
        return {k: (v.to(self.device) if isinstance(v, torch.Tensor) else v) for k, v in adapter(obs).items()}

    def _member_chunks(self, obs: Sequence[dict | None]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Each member's (num_envs, chunk_size, action_dim) chunk, fed the action executed last, and
        its (num_envs,) mean gate (members without gated attention left out). Rows of finished
        environments are zeros (NaN gates)."""
        n = len(obs)
        if self.batched:  # finished envs keep a live one's observation; their rows are ignored
            fill = next(o for o in obs if o is not None)
            groups = [list(range(n))]
            group_obs = [[o if o is not None else fill for o in obs]]
        else:
            groups = [[i] for i in range(n) if obs[i] is not None]
            group_obs = [[obs[idx[0]]] for idx in groups]
        encoded: list[tuple[Any, list[dict]]] = []  # members with equal adapters share one encoding
        chunks, gates = [], []
        for (policy, adapter), streams in zip(self.members, self._streams):
            inputs = next((x for a, x in encoded if a == adapter), None)
            if inputs is None:
                inputs = [self._inputs(adapter, o) for o in group_obs]
                encoded.append((adapter, inputs))
            rows: list[torch.Tensor | None] = [None] * n
            gate_rows = torch.full((n,), float("nan"))
            gated = False
            for idx, x in zip(groups, inputs):
                stream = streams[0] if self.batched else streams[idx[0]]
                if self._prev is not None:
                    x = {**x, "action": self._prev[idx]}
                out = stream.select_action(x)
                gate = mean_gate(stream)
                for k, i in enumerate(idx):
                    rows[i] = out[k]
                if gate is not None:
                    gated = True
                    gate_rows[idx] = gate.float().cpu()
            live = next(r for r in rows if r is not None)
            chunks.append(torch.stack([r if r is not None else torch.zeros_like(live) for r in rows]))
            if gated:
                gates.append(gate_rows)
        return chunks, gates

    def _chunk(self, obs: Sequence[dict | None]) -> torch.Tensor:
        chunks, gates = self._member_chunks(obs)
        if gates:
            self.gate_trace.append(gates[0].numpy())
        return chunks[0]

    @torch.no_grad()
    def act(self, obs: Sequence[dict | None], infos: Sequence[dict]) -> np.ndarray:
        """(num_envs, memory_stride, action_dim) actions to execute before the next call; ``None``
        marks a finished environment (its rows are not computed, and are ignored)."""
        if all(o is None for o in obs):
            raise ValueError("act() needs at least one live environment's observation")
        chunk = self._chunk(obs)
        executed = chunk[:, : self.stride]
        if self.temporal_ensemble is not None:
            preds = self._pending + [chunk]
            w = torch.exp(-self.temporal_ensemble * torch.arange(len(preds), dtype=chunk.dtype, device=chunk.device))
            executed = sum(wi * p[:, : self.stride] for wi, p in zip(w, preds)) / w.sum()
            # a chunk still predicts the steps after the next call if it has a full stride left beyond this one
            self._pending = [p[:, self.stride:] for p in preds if p.shape[1] >= 2 * self.stride]
        self._prev = executed[:, 0]
        return executed.cpu().numpy()


ENSEMBLE_REDUCTIONS = ("mean", "median")


class EnsembleAgent(PolicyAgent):
    """Several policies acting as one, e.g. the same recipe trained on different training seeds.

    At every call each member predicts a chunk from its own streaming memory (each reads its own
    adapter's inputs) and the executed chunk is their elementwise ``mean`` or ``median``. Every
    member is fed back the action actually executed, as a single policy is, so each memory holds
    what happened, not what that member alone would have done. Chunks longer than the shortest
    member's are cut to it. Temporal ensembling, if set, then runs on the combined chunks.
    """

    def __init__(self, members: Sequence[tuple[Any, Callable[[Sequence[dict]], dict]]], memory_stride: int = 1,
                 device: str | torch.device = "cpu", temporal_ensemble: float | None = None, reduce: str = "mean",
                 batched: bool = False):
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 policies, got {len(members)}")
        if reduce not in ENSEMBLE_REDUCTIONS:
            raise ValueError(f"unknown ensemble reduction {reduce!r}; choose one of {ENSEMBLE_REDUCTIONS}")
        for policy, _ in members[1:]:
            _check_stride(policy, memory_stride)
        super().__init__(members[0][0], members[0][1], memory_stride, device, temporal_ensemble, batched)
        self.members = [(p.eval().to(device), a) for p, a in members]
        self.reduce = reduce

    def _chunk(self, obs: Sequence[dict | None]) -> torch.Tensor:
        chunks, gates = self._member_chunks(obs)
        if len({c.shape[-1] for c in chunks}) > 1:
            raise ValueError(f"ensemble members predict different action sizes {[c.shape[-1] for c in chunks]}")
        horizon = min(c.shape[1] for c in chunks)
        stacked = torch.stack([c[:, :horizon] for c in chunks])
        # quantile interpolates: with two members the median is their mean, not the lower one
        chunk = stacked.mean(0) if self.reduce == "mean" else torch.quantile(stacked, 0.5, dim=0)
        if gates:
            self.gate_trace.append(torch.stack(gates).mean(0).numpy())
        return chunk


class ExpertAgent:
    """The task's scripted expert, run inside each env worker (it may read privileged state)."""

    kind = "expert"

    def __init__(self, noise: float = 0.0, memoryless: bool = False):
        self.expert_kwargs: dict[str, Any] = {"noise": noise, "memoryless": memoryless}
        self.gate_trace: list[np.ndarray] = []

    def reset(self, num_envs: int) -> None:
        pass
