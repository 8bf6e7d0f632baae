"""PRISM ablations the paper reports, one registered name each (all are PrismConfig switches).

gating     prism-nogate (no gate), prism-lineargate (one linear layer, as public references),
           prism-blindgate (one scalar gate per attention layer), prism-sink (attention sink
           instead of a gate); the gateless ones get a wider FFN to keep PRISM's size
attention  prism-tokendrop (attention token drop p=0.1 while training); the logit scale is
           an override: ``make_policy("prism", attn_logit_scale=0.125 .. 8)``
compression prism-m2 / -m9 / -m80 / -m200: compression factor m = k_tot / tokens kept per
           step. The kept tokens are round(k_tot / m) (at least 1 summary + the action
           token), so m reaches its named value only at the paper's token count
           (tokens_per_camera=198: k_tot=398 -> 199 / 44 / 5 / 2 tokens kept). At the default
           16 tokens per camera (k_tot=34) the kept tokens are 17 / 4 / 2 / 2: m80 and m200
           both collapse to the maximum compression, 1 summary + the action token (m=17).
memory n   an override, ``memory_steps=1 .. 512``; ``prism-nomem`` (n=1) is registered in prism.py.
"""

from __future__ import annotations

from .prism import PrismPolicy
from .registry import register_policy

# Without the MLP gate (2 d x d per block) a block loses ~33k parameters at d=128; widening the
# SwiGLU from 344 to 432 hidden units gives them back, so the gating study compares equal sizes
# (within 0.3% of PRISM). Pass ffn_mult=8/3 for the plain switch.
GATELESS_FFN_MULT = 3.375

register_policy("prism-nogate", PrismPolicy, "PRISM ablation: no attention gate (FFN widened to equal size)",
                gate="none", ffn_mult=GATELESS_FFN_MULT)
register_policy("prism-lineargate", PrismPolicy, "PRISM ablation: gate g(x) is one linear layer", gate="linear")
register_policy("prism-blindgate", PrismPolicy,
                "PRISM ablation: one scalar gate per attention layer (FFN widened to equal size)",
                gate="blind", ffn_mult=GATELESS_FFN_MULT)
register_policy("prism-sink", PrismPolicy, "PRISM ablation: attention sink instead of a gate (FFN widened to equal size)",
                gate="sink", ffn_mult=GATELESS_FFN_MULT)
register_policy("prism-tokendrop", PrismPolicy, "PRISM ablation: attention token drop p=0.1", attn_token_drop=0.1)
for _m in (2, 9, 80, 200):
    register_policy(f"prism-m{_m}", PrismPolicy, f"PRISM ablation: compression factor m={_m} "
                    "(reached at the paper's 198 tokens per camera)", compression=float(_m))
