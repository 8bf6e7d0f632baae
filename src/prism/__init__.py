"""PRISM: a visuomotor policy with hierarchical short-term memory.

    import prism
    policy = prism.make_policy("prism", state_dim=9, action_dim=7, memory_steps=128)
    loss, metrics = policy(batch)                 # training: every step of the window
    chunks = policy.predict_action_chunk(batch)   # (B, T, H, Da)
    policy.reset(batch_size=1); policy.select_action(obs)   # streaming with a KV cache
"""

from .config import ConfigError, PolicyConfig
from .policies import (BatchError, Policy, available_policies, load_policy, make_config, make_policy,
                       policy_spec, register_policy)

__version__ = "0.1.0"

__all__ = ["Policy", "PolicyConfig", "ConfigError", "BatchError", "available_policies", "load_policy",
           "make_config", "make_policy", "policy_spec", "register_policy", "__version__"]
