"""The policy API every architecture shares, and the parts every architecture shares.

A policy = observation tokenizer (shared) -> memory backbone (the thing being compared)
-> action-chunk head and loss (shared). Subclasses implement only the backbone:

    encode(tokens, prefix, timestep, step_pad) -> (B, T, d)   all steps of a window at once
    init_memory(batch_size)                    -> streaming state (KV cache, hidden state)
    encode_step(tokens, prefix, t, memory)     -> (B, d)      one new step
    memory_nbytes(memory)                      -> bytes held in the streaming state

Batch keys follow LeRobot: ``observation.state`` (B,T,Dp), ``observation.features.<cam>``
(B,T,K,D) or ``observation.images.<cam>`` (B,T,C,H,W), ``task`` (list of strings or
(B, text_dim) / (B, L, text_dim) embeddings), ``action`` (B,T,H,Da) chunk targets, and
``<key>_is_pad`` masks. Optional: ``action_is_context`` (B,T,H), actions that were executed
(history: each still feeds the next step's previous action) but are not targets;
``observation.timestep`` (B,T) absolute step indices used as rotary positions (default
0..T-1); ``observation.previous_action`` (B,Da) the action executed just before the window's
first step, with ``observation.previous_action_is_pad`` (B,).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from ..config import ConfigError, PolicyConfig
from ..nn.heads import ActionChunkHead, bc_loss


class BatchError(ValueError):
    """A batch or observation that does not match the policy's config."""


def _shape(x: Any) -> str:
    return str(tuple(x.shape)) if isinstance(x, Tensor) else type(x).__name__


class ObservationTokenizer(nn.Module):
    """Turns one step's observation into k_tot = 1 + cams*K + 1 tokens of width d_model.

    Token order per step: [proprio, camera_0 tokens.., camera_1 tokens.., previous action].
    Image tokens get a learned spatial position and a camera embedding; the language
    instruction becomes a static prefix.
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.action_proj = nn.Linear(cfg.action_dim, d)
        self.no_action = nn.Parameter(torch.zeros(d))
        self.type_embed = nn.Parameter(torch.randn(2, d) * 0.02)  # proprio, previous action
        if cfg.cameras:
            self.feature_proj = nn.Linear(cfg.feature_dim, d)
            self.camera_embed = nn.Parameter(torch.randn(len(cfg.cameras), d) * 0.02)
            self.spatial_embed = nn.Parameter(torch.randn(cfg.tokens_per_camera, d) * 0.02)
        self.vision = None
        if cfg.vision_encoder is not None:
            from ..encoders.vision import build_vision_encoder

            self.vision = build_vision_encoder(cfg.vision_encoder, image_size=cfg.image_size,
                                               num_tokens=cfg.tokens_per_camera, feature_dim=cfg.feature_dim,
                                               cnn_width=cfg.cnn_width)
        self.text_proj = nn.Linear(cfg.text_dim, d) if cfg.use_language else None

    def visual_tokens(self, features: list[Tensor]) -> Tensor:
        """features: per camera (..., K, D) -> (..., cams*K, d)."""
        out = [self.feature_proj(f) + self.spatial_embed + self.camera_embed[i] for i, f in enumerate(features)]
        return torch.cat(out, dim=-2)

    def encode_images(self, images: Tensor) -> Tensor:
        """images (..., C, H, W) uint8 or float in [0,1] -> features (..., K, D)."""
        lead = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:])
        if not torch.is_floating_point(x):
            x = x.float() / 255.0
        return self.vision(x).reshape(*lead, self.cfg.tokens_per_camera, self.cfg.feature_dim)

    def forward(self, state: Tensor, features: list[Tensor], prev_action: Tensor, prev_valid: Tensor,
                language: Tensor | None = None) -> Tensor:
        """state (..., Dp), features per camera (..., K, D), prev_action (..., Da), prev_valid (...);
        language (B, d) from :meth:`step_language`, added to the proprio token of every step."""
        s = self.state_proj(state) + self.type_embed[0]
        if language is not None:
            s = s + language.view(language.shape[0], *([1] * (s.dim() - 2)), -1)
        s = s.unsqueeze(-2)
        a = torch.where(prev_valid[..., None], self.action_proj(prev_action), self.no_action)
        a = (a + self.type_embed[1]).unsqueeze(-2)
        parts = [s]
        if features:
            parts.append(self.visual_tokens(features))
        parts.append(a)
        return torch.cat(parts, dim=-2)

    def prefix(self, text: Tensor | None) -> Tensor | None:
        """(B, L, d) static prefix tokens (``language="prefix"``)."""
        if self.text_proj is None or text is None or self.cfg.language != "prefix":
            return None
        if text.dim() == 2:
            text = text[:, None]
        return self.text_proj(text)

    def step_language(self, text: Tensor | None) -> Tensor | None:
        """(B, d) instruction vector added to each step (``language="step"``)."""
        if self.text_proj is None or text is None or self.cfg.language != "step":
            return None
        if text.dim() == 3:
            text = text.mean(1)
        return self.text_proj(text)


class Normalizer(nn.Module):
    """Mean/std normalisation of proprio and actions; the statistics are saved with the model."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.language = cfg.use_language and cfg.normalize_language
        if self.language:
            self.register_buffer("task_mean", torch.zeros(cfg.text_dim))
            self.register_buffer("task_std", torch.ones(cfg.text_dim))

    def set(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        keys = [("observation.state", "state"), ("action", "action")]
        if self.language:
            if "task" not in stats:
                raise BatchError("normalize_language is on but the normalization stats have no 'task' entry "
                                 "(instruction-embedding mean / std); the training data's stats provide it")
            keys.append(("task", "task"))
        for key, prefix in keys:
            if key not in stats:
                continue
            for stat in ("mean", "std"):
                buf = getattr(self, f"{prefix}_{stat}")
                value = torch.as_tensor(stats[key][stat], dtype=buf.dtype).reshape(-1)
                if value.shape != buf.shape:
                    raise BatchError(f"normalization stats for '{key}' {stat} have shape {tuple(value.shape)}, "
                                     f"expected {tuple(buf.shape)}")
                if stat == "std":
                    value = value.clamp_min(1e-4)
                buf.copy_(value)

    def state(self, x: Tensor) -> Tensor:
        return (x - self.state_mean) / self.state_std

    def action(self, x: Tensor) -> Tensor:
        return (x - self.action_mean) / self.action_std

    def unaction(self, x: Tensor) -> Tensor:
        return x * self.action_std + self.action_mean

    def task(self, x: Tensor) -> Tensor:
        return (x - self.task_mean) / self.task_std if self.language else x


class Policy(nn.Module):
    """Base class: shared tokenizer, head, loss, validation, streaming and save/load."""

    config_class: type[PolicyConfig] = PolicyConfig

    def __init__(self, config: PolicyConfig, name: str | None = None):
        super().__init__()
        if not isinstance(config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config).__name__}")
        self.config = config
        self.name = name or type(self).__name__.lower()
        self.tokenizer = ObservationTokenizer(config)
        self.normalizer = Normalizer(config)
        self.head = ActionChunkHead(config.d_model, config.head_hidden, config.chunk_size, config.action_dim,
                                    loss=config.loss, components=config.head_components)
        # privileged diagnostic (PolicyConfig.memory_label_weight): reads the memory class off the head's input
        if config.memory_label_weight > 0 and config.memory_classes < 2:
            raise ConfigError(f"memory_label_weight={config.memory_label_weight} needs memory_classes >= 2 (got "
                              f"{config.memory_classes}): train with data.memory_labels=true, which reads them "
                              "from ReMemBench data")
        self.memory_label_head = (nn.Linear(config.d_model, config.memory_classes)
                                  if config.memory_label_weight > 0 else None)
        # hindsight auxiliary (PolicyConfig.final_state_weight): predicts where the episode ends
        self.final_state_head = (nn.Linear(config.d_model, config.state_dim)
                                 if config.final_state_weight > 0 else None)
        self._memory: Any = None
        self._t = 0
        self._batch_size = 0
        self._prefix: Tensor | None = None
        self._language: Tensor | None = None

    # ---------------------------------------------------------------- backbone interface --
    def encode(self, tokens: Tensor, prefix: Tensor | None, timestep: Tensor, step_pad: Tensor) -> Tensor:
        raise NotImplementedError

    def init_memory(self, batch_size: int) -> Any:
        raise NotImplementedError

    def encode_step(self, tokens: Tensor, prefix: Tensor | None, t: int, memory: Any) -> Tensor:
        raise NotImplementedError

    def memory_nbytes(self, memory: Any) -> int:
        return 0

    def extra_observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-step observation keys beyond the shared layout, with their shapes (no batch dim)."""
        return {}

    def auxiliary_loss(self, features: Tensor, batch: Mapping[str, Any], valid_steps: Tensor) -> dict[str, Tensor]:
        """Extra losses an architecture adds (e.g. past-token prediction). Default: none."""
        return {}

    # ---------------------------------------------------------------- text -----------------
    def _text(self, task: Any, batch_size: int) -> Tensor | None:
        if not self.config.use_language:
            return None
        if task is None:
            raise BatchError("missing key 'task': give the instruction strings (list of B str) or their "
                             f"embeddings (B, {self.config.text_dim}); or build the policy with use_language=False")
        if isinstance(task, str):
            task = [task] * batch_size
        if isinstance(task, (list, tuple)):
            from ..encoders.text import encode_instructions

            if len(task) != batch_size:
                raise BatchError(f"'task' has {len(task)} instructions, expected one per batch row ({batch_size})")
            task = encode_instructions(list(task), dim=self.config.text_dim)
        if not isinstance(task, Tensor) or task.dim() not in (2, 3) or task.shape[0] != batch_size \
                or task.shape[-1] != self.config.text_dim:
            raise BatchError(f"'task' has shape {_shape(task)}, expected ({batch_size}, {self.config.text_dim}) "
                             f"or ({batch_size}, L, {self.config.text_dim}), or a list of {batch_size} strings")
        _check_finite("task", task)
        task = task.to(self.tokenizer.state_proj.weight.device, self.tokenizer.state_proj.weight.dtype)
        return self.normalizer.task(task)

    # ---------------------------------------------------------------- batch path -----------
    def _step_inputs(self, batch: Mapping[str, Any], lead: tuple[int, ...]) -> tuple[Tensor, list[Tensor]]:
        """Validated, normalised state and per-camera features with leading dims ``lead``."""
        cfg = self.config
        state = _get(batch, "observation.state", (*lead, cfg.state_dim))
        feats = []
        for cam in cfg.cameras:
            if cfg.vision_encoder is None:
                key = f"observation.features.{cam}"
                if key not in batch:
                    _missing_camera(batch, cam, "features", cfg)
                feats.append(_get(batch, key, (*lead, cfg.tokens_per_camera, cfg.feature_dim)))
            else:
                key = f"observation.images.{cam}"
                if key not in batch:
                    _missing_camera(batch, cam, "images", cfg)
                img = _get(batch, key, (*lead, 3, cfg.image_size, cfg.image_size), allow_int=True)
                feats.append(self.tokenizer.encode_images(img))
        return self.normalizer.state(state), feats

    def _encode_batch(self, batch: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
        """(features (B,T,d), step_pad (B,T))."""
        if "observation.state" not in batch:
            raise BatchError(f"missing key 'observation.state'; the batch has {sorted(batch)}")
        st = batch["observation.state"]
        if not isinstance(st, Tensor) or st.dim() != 3:
            raise BatchError(f"'observation.state' has shape {_shape(st)}, expected (B, T, {self.config.state_dim})")
        b, t = st.shape[:2]
        state, feats = self._step_inputs(batch, (b, t))
        device = state.device
        step_pad = _get_mask(batch, "observation.state_is_pad", (b, t), device)
        # executed actions: action[:, t, 0] (chunk targets) or action[:, t] (executed only)
        act = batch.get("action")
        prev = torch.zeros(b, t, self.config.action_dim, device=device)
        prev_valid = torch.zeros(b, t, dtype=torch.bool, device=device)
        if act is not None:
            if not isinstance(act, Tensor) or act.dim() not in (3, 4):
                raise BatchError(f"'action' has shape {_shape(act)}, expected (B, T, H, {self.config.action_dim}) "
                                 f"or executed actions (B, T, {self.config.action_dim})")
            executed = act[:, :, 0] if act.dim() == 4 else act
            if tuple(executed.shape) != (b, t, self.config.action_dim):
                raise BatchError(f"'action' has shape {_shape(act)}, expected ({b}, {t}, H, {self.config.action_dim})")
            _check_finite("action", executed)
            prev[:, 1:] = self.normalizer.action(executed[:, :-1].float())
            prev_valid[:, 1:] = ~step_pad[:, :-1]
            if act.dim() == 4 and "action_is_pad" in batch:
                prev_valid[:, 1:] &= ~_get_mask(batch, "action_is_pad", tuple(act.shape[:3]), device)[:, :-1, 0]
        if "observation.previous_action" in batch:
            p0 = _get(batch, "observation.previous_action", (b, self.config.action_dim))
            prev[:, 0] = self.normalizer.action(p0)
            prev_valid[:, 0] = ~_get_mask(batch, "observation.previous_action_is_pad", (b,), device)
        prev_valid = self._drop_prev_actions(prev_valid)
        text = self._text(batch.get("task"), b)
        tokens = self.tokenizer(state, feats, prev, prev_valid, self.tokenizer.step_language(text))
        prefix = self.tokenizer.prefix(text)
        if "observation.timestep" in batch:
            timestep = batch["observation.timestep"]
            if not isinstance(timestep, Tensor) or tuple(timestep.shape) != (b, t):
                raise BatchError(f"'observation.timestep' has shape {_shape(timestep)}, expected ({b}, {t})")
            timestep = timestep.to(device=device, dtype=torch.long)
        else:
            timestep = torch.arange(t, device=device).expand(b, t)
        return self.encode(tokens, prefix, timestep, step_pad), step_pad

    def _drop_prev_actions(self, prev_valid: Tensor) -> Tensor:
        """prev_action_drop: while training, each previous-action token becomes "no action" with
        that probability; at 1 it always does, in training and in inference alike."""
        p = self.config.prev_action_drop
        if p >= 1.0:
            return torch.zeros_like(prev_valid)
        if p > 0.0 and self.training:
            return prev_valid & (torch.rand(prev_valid.shape, device=prev_valid.device) >= p)
        return prev_valid

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """Behavior-cloning loss supervising every timestep of the window (causally)."""
        cfg = self.config
        if "action" not in batch:
            raise BatchError("missing key 'action': training needs chunk targets of shape "
                             f"(B, T, {cfg.chunk_size}, {cfg.action_dim})")
        feats, step_pad = self._encode_batch(batch)
        b, t = step_pad.shape
        target = _get(batch, "action", (b, t, cfg.chunk_size, cfg.action_dim))
        valid = ~_get_mask(batch, "action_is_pad", (b, t, cfg.chunk_size), target.device) & ~step_pad[..., None]
        if "action_is_context" in batch:  # executed by a driver: history for the memory, not a target
            valid &= ~_get_mask(batch, "action_is_context", (b, t, cfg.chunk_size), target.device)
        pred, extra = self.head(feats)
        loss = bc_loss(cfg.loss, pred, extra, self.normalizer.action(target), valid)
        metrics = {"bc_loss": float(loss.detach())}
        for name, aux in self.auxiliary_loss(feats, batch, ~step_pad).items():
            loss = loss + aux
            metrics[name] = float(aux.detach())
        if self.memory_label_head is not None:
            label_loss, accuracy = self.memory_label_loss(feats, batch, ~step_pad)
            loss = loss + cfg.memory_label_weight * label_loss
            metrics.update(memory_label_loss=float(label_loss.detach()), memory_label_accuracy=accuracy)
        if self.final_state_head is not None:
            final_loss = self.final_state_loss(feats, batch, ~step_pad)
            loss = loss + cfg.final_state_weight * final_loss
            metrics["final_state_loss"] = float(final_loss.detach())
        with torch.no_grad():
            err = (self.normalizer.unaction(pred) - target).abs().mean(-1)
            metrics["action_l1"] = float((err * valid).sum() / valid.sum().clamp_min(1))
        metrics["loss"] = float(loss.detach())
        return loss, metrics

    def memory_label_loss(self, features: Tensor, batch: Mapping[str, Any], valid_steps: Tensor) -> tuple[Tensor, float]:
        """Cross-entropy of the episode's memory class read off every valid step's features, and its
        accuracy. Rows labelled -1 (no label) are left out."""
        if "memory_class" not in batch:
            raise BatchError("memory_label_weight > 0 needs the key 'memory_class' (B,) of episode memory classes: "
                             "train with data.memory_labels=true on ReMemBench data")
        b, t = valid_steps.shape
        labels = batch["memory_class"]
        if not isinstance(labels, Tensor) or tuple(labels.shape) != (b,) or labels.is_floating_point():
            raise BatchError(f"'memory_class' has shape {_shape(labels)}, expected ({b},) integers (-1: no label)")
        labels = labels.to(features.device, torch.long)
        k = self.config.memory_classes
        if bool(((labels < -1) | (labels >= k)).any()):
            raise BatchError(f"'memory_class' holds {sorted(set(labels.tolist()))}, outside -1..{k - 1} "
                             f"(memory_classes={k})")
        keep = valid_steps & (labels >= 0)[:, None]
        logits = self.memory_label_head(features[keep])
        if logits.shape[0] == 0:  # no labelled step in this batch: nothing to learn (and a finite metric)
            return features.sum() * 0.0, 0.0
        target = labels[:, None].expand(b, t)[keep]
        accuracy = float((logits.detach().argmax(-1) == target).float().mean())
        return nn.functional.cross_entropy(logits, target), accuracy

    def final_state_loss(self, features: Tensor, batch: Mapping[str, Any], valid_steps: Tensor) -> Tensor:
        """Mean squared error, in normalised state units, between the episode's last proprio state
        and its prediction from every valid step's features."""
        if "final_state" not in batch:
            raise BatchError("final_state_weight > 0 needs the key 'final_state' (B, state_dim): each episode's "
                             "last proprio state; train with data.final_states=true")
        b = valid_steps.shape[0]
        target = _get(batch, "final_state", (b, self.config.state_dim))
        target = self.normalizer.state(target.to(features.device, features.dtype))
        pred = self.final_state_head(features[valid_steps])
        if pred.shape[0] == 0:
            return features.sum() * 0.0
        rows = target[:, None].expand(b, valid_steps.shape[1], -1)[valid_steps]
        return ((pred - rows) ** 2).mean()

    @torch.no_grad()
    def predict_action_chunk(self, batch: Mapping[str, Any]) -> Tensor:
        """The chunk predicted at every step of the window: (B, T, H, Da), unnormalised."""
        feats, _ = self._encode_batch(batch)
        return self.normalizer.unaction(self.head(feats)[0])

    # ---------------------------------------------------------------- streaming ------------
    def reset(self, batch_size: int = 1) -> None:
        """Start new episodes: clears the KV cache / recurrent state."""
        self._batch_size = batch_size
        self._t = 0
        self._prefix = self._language = None
        self._memory = self.init_memory(batch_size)

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any]) -> Tensor:
        """One step: obs holds (B, ...) entries and ``action`` (B, Da), the action executed at
        the previous step (absent at the first step). Returns the chunk (B, H, Da)."""
        if self._memory is None and self._batch_size == 0:
            raise RuntimeError("call policy.reset(batch_size) before select_action")
        b = self._batch_size
        state, feats = self._step_inputs(obs, (b,))
        device = state.device
        prev = torch.zeros(b, self.config.action_dim, device=device)
        prev_valid = torch.zeros(b, dtype=torch.bool, device=device)
        if obs.get("action") is not None and self._t > 0:
            prev = self.normalizer.action(_get(obs, "action", (b, self.config.action_dim)))
            prev_valid[:] = True
        prev_valid = self._drop_prev_actions(prev_valid)
        if self._t == 0:
            text = self._text(obs.get("task"), b)
            self._prefix, self._language = self.tokenizer.prefix(text), self.tokenizer.step_language(text)
        tokens = self.tokenizer(state, feats, prev, prev_valid, self._language)
        feat = self.encode_step(tokens, self._prefix, self._t, self._memory)
        self._t += 1
        return self.normalizer.unaction(self.head(feat)[0])

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the streaming state right now (KV cache or recurrent state)."""
        return self.memory_nbytes(self._memory) if self._memory is not None else 0

    # ---------------------------------------------------------------- persistence ----------
    def set_normalization(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """stats like {"observation.state": {"mean", "std"}, "action": {"mean", "std"}}."""
        self.normalizer.set(stats)

    def num_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def save_pretrained(self, path: str | Path) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into the folder ``path``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        meta = {"policy": self.name, "config_class": type(self.config).__name__, "config": self.config.to_dict()}
        tmp = path / "config.json.tmp"
        tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
        tmp.replace(path / "config.json")
        state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        save_file(state, str(path / "model.safetensors.tmp"), metadata={"policy": self.name})
        (path / "model.safetensors.tmp").replace(path / "model.safetensors")
        return path

    def load_weights(self, path: str | Path, strict: bool = True) -> None:
        state = load_file(str(Path(path)))
        missing, unexpected = self.load_state_dict(state, strict=False)
        if strict and (missing or unexpected):
            raise ValueError(f"weights in {path} do not match {self.name}: missing {missing[:5]}, "
                             f"unexpected {unexpected[:5]}")


# -------------------------------------------------------------------- validation helpers --
def _check_finite(key: str, x: Tensor) -> None:
    if torch.is_floating_point(x) and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise BatchError(f"'{key}' contains {bad} NaN/inf value(s) (shape {tuple(x.shape)}); "
                         "clean or mask the input before calling the policy")


def _get(batch: Mapping[str, Any], key: str, expected: tuple[int, ...], allow_int: bool = False) -> Tensor:
    if key not in batch:
        raise BatchError(f"missing key '{key}' (expected shape {expected}); the batch has {sorted(batch)}")
    x = batch[key]
    if not isinstance(x, Tensor):
        raise BatchError(f"'{key}' must be a torch.Tensor of shape {expected}, got {type(x).__name__}")
    if tuple(x.shape) != tuple(expected):
        raise BatchError(f"'{key}' has shape {tuple(x.shape)}, expected {tuple(expected)}")
    if not torch.is_floating_point(x):
        if not allow_int:
            x = x.float()
    else:
        _check_finite(key, x)
        x = x.float() if x.dtype in (torch.float16, torch.float64) else x
    return x


def _get_mask(batch: Mapping[str, Any], key: str, expected: tuple[int, ...], device) -> Tensor:
    if key not in batch:
        return torch.zeros(expected, dtype=torch.bool, device=device)
    m = batch[key]
    if not isinstance(m, Tensor) or tuple(m.shape) != tuple(expected):
        raise BatchError(f"'{key}' has shape {_shape(m)}, expected {tuple(expected)}")
    return m.to(device=device, dtype=torch.bool)


def _missing_camera(batch: Mapping[str, Any], cam: str, kind: str, cfg: PolicyConfig) -> None:
    prefix = f"observation.{kind}."
    present = sorted(k[len(prefix):] for k in batch if isinstance(k, str) and k.startswith(prefix))
    other = "images" if kind == "features" else "features"
    hint = ""
    if any(isinstance(k, str) and k.startswith(f"observation.{other}.") for k in batch):
        hint = (f"; the batch carries observation.{other}.* instead — "
                + ("set vision_encoder='cnn' or 'vit' to encode pixels" if other == "images"
                   else "set vision_encoder=None to use pre-encoded features"))
    raise BatchError(f"missing key 'observation.{kind}.{cam}': the policy expects cameras {list(cfg.cameras)}, "
                     f"the batch has {present}{hint}")
