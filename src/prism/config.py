"""Typed, validated configuration shared by every policy.

Every architecture's config is a subclass of :class:`PolicyConfig`, so the observation
layout (state, cameras, visual tokens, actions), the token width and the loss are the same
for all of them: comparisons between memory architectures are fair by construction.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, fields
from typing import Any

GATES = ("mlp", "linear", "blind", "none", "sink")
LOSSES = ("l1", "l2", "gaussian", "gmm", "wta")
DEFAULT_CAMERAS = ("robot0_agentview_center", "robot0_eye_in_hand")


class ConfigError(ValueError):
    """An invalid configuration value; the message names the field and the allowed values."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass
class PolicyConfig:
    """Fields every policy shares. All of these are public, documented names.

    Observation layout
      state_dim          size of ``observation.state`` (proprio) per step
      action_dim         size of one action
      cameras            camera names; batch keys are ``observation.images.<cam>`` (pixels)
                         or ``observation.features.<cam>`` (pre-encoded tokens)
      tokens_per_camera  visual tokens per camera per step (K)
      feature_dim        width of one pre-encoded visual token (D)
      vision_encoder     None: the batch carries ``observation.features.*``;
                         "cnn" / "vit": the policy encodes ``observation.images.*`` itself
      image_size         square image side for a trainable vision encoder
      cnn_width          channels of the "cnn" encoder's first stage (doubled at stages 2 and 3);
                         its cost grows about with the square of the width
      use_language       whether the policy reads the ``task`` instruction
      language           "step": the instruction embedding is added to every step's proprio
                         token (default: attention stays purely relative in time);
                         "prefix": a static prefix token as in the paper. Caution: an unrotated
                         prefix under temporal RoPE lets attention read absolute time, a clock
                         that even a memoryless policy can use on timing tasks.
      text_dim           width of an instruction embedding (MiniLM: 384)
      normalize_language standardise each instruction-embedding dimension by its mean / std
                         over the training demos' instructions (saved with the model), so
                         words that tell demos apart (a duration, a side) are not drowned by
                         what every instruction shares; a sentence encoder maps instructions
                         that differ in one number to cosine ~0.99
    Memory and prediction
      memory_steps       memory budget n: at step t the policy sees steps t-n+1 .. t
      chunk_size         actions predicted per step (H)
    Backbone width
      d_model, n_layers, n_heads, ffn_mult, dropout
    Attention details (shared by every attention-based architecture)
      gate               post-attention gate: "mlp" (paper), "linear" (public references),
                         "blind" (one scalar per layer), "none", "sink" (attention sink, no gate)
      attn_token_drop    probability of dropping a key token from attention while training
      attn_logit_scale   multiplies the attention logits (1 = standard 1/sqrt(d_head))
    Inputs
      prev_action_drop   probability, while training, of replacing a step's previous-action
                         token with the "no action" token (a copycat guard: with the whole
                         action history in memory a policy can continue a demonstration's
                         motion instead of reading the scene); 1 removes the token everywhere
    Loss
      loss               "l1", "l2", "gaussian" (negative log-likelihood), "gmm" (a mixture of
                         head_components Gaussians over the whole chunk) or "wta" (winner-take-
                         all: head_components candidate chunks, the nearest one learns by L1,
                         and a score per candidate learns which one that is). gmm and wta act
                         on the most probable component, so they commit to one mode of the
                         demonstrations instead of averaging them
      head_components    components of the "gmm" / "wta" heads
      head_hidden        hidden width of the 2-layer action-chunk MLP
    Privileged diagnostic (off by default; never part of a benchmark entry)
      memory_label_weight  weight of an auxiliary cross-entropy that asks a linear head to read
                         the episode's memory class (``memory_class``: ReMemBench's ep_meta
                         label, e.g. which drawer holds the named bottle) off the action head's
                         input at every step. It tells apart "the memory cannot hold the cue"
                         from "behaviour cloning does not teach it to": the label is
                         privileged, so a policy trained with it is a diagnostic, not a result
      memory_classes     number of memory classes (from the data: ``data.memory_labels=true``)
    Hindsight auxiliary (off by default; needs nothing the demonstrations do not hold)
      final_state_weight weight of an auxiliary loss that asks a linear head to predict, at every
                         step, the episode's last proprio state (``final_state``, normalised like
                         the state; ``data.final_states=true``) off the action head's input. Where
                         the episode ends is what a memory task's cue decides (which drawer, which
                         spot), so the loss asks the memory for it from the first step, with no
                         label beyond the demonstration's own last observation; nothing extra is
                         needed to act. A policy trained with it is an entry of its own
    """

    state_dim: int = 16
    action_dim: int = 11
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    tokens_per_camera: int = 16
    feature_dim: int = 128
    vision_encoder: str | None = None
    image_size: int = 128
    cnn_width: int = 32
    use_language: bool = True
    language: str = "step"
    text_dim: int = 384
    normalize_language: bool = False
    memory_steps: int = 64
    chunk_size: int = 32
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    ffn_mult: float = 8 / 3
    dropout: float = 0.0
    gate: str = "mlp"
    attn_token_drop: float = 0.0
    attn_logit_scale: float = 1.0
    prev_action_drop: float = 0.0
    loss: str = "l1"
    head_components: int = 5
    head_hidden: int = 512
    memory_label_weight: float = 0.0
    memory_classes: int = 0
    final_state_weight: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.cameras, str):
            self.cameras = (self.cameras,)
        self.cameras = tuple(self.cameras)
        for name in ("state_dim", "action_dim", "tokens_per_camera", "feature_dim", "text_dim",
                     "memory_steps", "chunk_size", "d_model", "n_layers", "n_heads",
                     "head_hidden", "image_size", "cnn_width", "head_components"):
            value = getattr(self, name)
            _check(isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                   f"{name} must be a positive integer, got {value!r}")
        _check(len(self.cameras) >= 0 and len(set(self.cameras)) == len(self.cameras),
               f"cameras must be distinct names, got {self.cameras!r}")
        _check(all(isinstance(c, str) and c and "." not in c for c in self.cameras),
               f"camera names must be non-empty strings without '.', got {self.cameras!r}")
        _check(self.d_model % self.n_heads == 0,
               f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        _check((self.d_model // self.n_heads) % 2 == 0,
               f"d_model / n_heads must be even for rotary embeddings, got {self.d_model // self.n_heads}")
        _check(self.gate in GATES, f"gate must be one of {GATES}, got {self.gate!r}")
        _check(self.language in ("step", "prefix"), f"language must be 'step' or 'prefix', got {self.language!r}")
        _check(self.loss in LOSSES, f"loss must be one of {LOSSES}, got {self.loss!r}")
        _check(self.vision_encoder in (None, "cnn", "vit"),
               f"vision_encoder must be None, 'cnn' or 'vit', got {self.vision_encoder!r}")
        _check(0.0 <= self.attn_token_drop < 1.0,
               f"attn_token_drop must be in [0, 1), got {self.attn_token_drop}")
        _check(self.attn_logit_scale > 0, f"attn_logit_scale must be > 0, got {self.attn_logit_scale}")
        _check(0.0 <= self.prev_action_drop <= 1.0,
               f"prev_action_drop must be in [0, 1], got {self.prev_action_drop}")
        _check(0.0 <= self.dropout < 1.0, f"dropout must be in [0, 1), got {self.dropout}")
        _check(self.ffn_mult > 0, f"ffn_mult must be > 0, got {self.ffn_mult}")
        _check(isinstance(self.memory_classes, int) and not isinstance(self.memory_classes, bool)
               and self.memory_classes >= 0, f"memory_classes must be an integer >= 0, got {self.memory_classes!r}")
        _check(math.isfinite(self.memory_label_weight) and self.memory_label_weight >= 0,
               f"memory_label_weight must be a finite number >= 0, got {self.memory_label_weight}")
        _check(math.isfinite(self.final_state_weight) and self.final_state_weight >= 0,
               f"final_state_weight must be a finite number >= 0, got {self.final_state_weight}")

    # Derived sizes -------------------------------------------------------------------------
    @property
    def tokens_per_step(self) -> int:
        """k_tot: 1 proprio + K visual per camera + 1 previous-action token."""
        return 1 + len(self.cameras) * self.tokens_per_camera + 1

    # (De)serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["cameras"] = list(self.cameras)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PolicyConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(
                f"{cls.__name__} has no field(s) {unknown}; known fields: {sorted(known)}")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def __str__(self) -> str:  # printable: one field per line
        lines = [f"{type(self).__name__}("]
        lines += [f"  {k} = {v!r}" for k, v in self.to_dict().items()]
        return "\n".join(lines + [")"])


def config_fields(cls: type) -> set[str]:
    return {f.name for f in fields(cls)}


__all__ = ["PolicyConfig", "ConfigError", "GATES", "LOSSES", "DEFAULT_CAMERAS",
           "config_fields"]
