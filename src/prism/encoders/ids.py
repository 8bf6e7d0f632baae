"""The frozen-encoder id grammar, without torch: configs check an id where they are built, before
any data is read (``prism.encoders.frozen`` builds the encoder the id names)."""

from __future__ import annotations

import math
import re

ENCODER_KINDS = ("patch<K>[x<P>]", "cnn-random[-<seed>]", "vit-mae:<folder>", "resnet18:<file>")
PATCH_ID = re.compile(r"patch(\d+)(?:x(\d+))?")
CNN_RANDOM_ID = re.compile(r"cnn-random(?:-(\d+))?")


class EncoderIdError(ValueError):
    """An encoder id that names no known encoder, or whose weights cannot be found."""


def encoder_kind(encoder_id: str) -> str:
    """``"patch"``, ``"cnn-random"``, ``"vit-mae"`` or ``"resnet18"``; EncoderIdError for anything
    else, and for a patch grid that cannot be built (K not square, P = 0). Only the id's form is
    checked here (a weights path is checked when the encoder is built)."""
    if not isinstance(encoder_id, str) or not encoder_id:
        raise EncoderIdError(f"encoder id must be a non-empty string, got {encoder_id!r}; "
                             f"known kinds: {', '.join(ENCODER_KINDS)}")
    if m := PATCH_ID.fullmatch(encoder_id):
        k, pool = int(m[1]), int(m[2] or 1)
        if k < 1 or math.isqrt(k) ** 2 != k:
            raise EncoderIdError(f"encoder id {encoder_id!r}: patch<K> needs a square K (4, 9, 16, 64, ...) for "
                                 f"its sqrt(K) x sqrt(K) grid of patches, got K={k}")
        if pool < 1:
            raise EncoderIdError(f"encoder id {encoder_id!r}: patch<K>x<P> needs P >= 1 pixels per patch side")
        return "patch"
    if CNN_RANDOM_ID.fullmatch(encoder_id):
        return "cnn-random"
    kind, _, arg = encoder_id.partition(":")
    if kind in ("vit-mae", "resnet18") and arg:
        return kind
    raise EncoderIdError(f"unknown encoder id {encoder_id!r}; known kinds: {', '.join(ENCODER_KINDS)} "
                         "(e.g. 'patch16', 'patch4x8', 'cnn-random', 'vit-mae:runs/mae', 'resnet18:weights/resnet18.pth')")
