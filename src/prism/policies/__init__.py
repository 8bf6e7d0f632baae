"""Policies: one file per architecture family, all registered in :mod:`.registry`."""

from .base import BatchError, Policy
from .registry import available_policies, load_policy, make_config, make_policy, policy_spec, register_policy

__all__ = ["Policy", "BatchError", "available_policies", "load_policy", "make_config", "make_policy",
           "policy_spec", "register_policy"]
