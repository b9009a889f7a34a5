"""The MPC safety shields of paper §3.2, one file a part:

- `formulation` — the OCPs written once: the unicycle, the barrier, the dynamic cost (Eq. mpc_mod),
  the tuned constraints and their elastic fallback (Eq. mpc), the plan check both shields end with;
- `solver` — result type, input checks, initial guesses, the projected Newton driver, codegen cache;
- `dynamic` — DynamicShield (weights from the supervisor at every call);
- `tuned` — TunedShield (hard clearance constraints, fixed weights);
- `reference` — IpoptReference (IPOPT on the same definitions, for tests and benchmarks).

>>> from dynshield_ros.core.shield import DynamicShield
>>> res = DynamicShield(default_config()).solve(a_rl, obstacles, weights)
"""
from .dynamic import DynamicShield
from .formulation import (
           barrier,
           dynamic_cost,
           obstacle_gaps,
           plan_hazard,
           rollout,
           tuned_elastic_cost,
           tuned_violation,
)
from .reference import IpoptReference
from .solver import ShieldResult, cache_dir, compile_library
from .tuned import TunedShield

__all__ = [
           "DynamicShield",
           "IpoptReference",
           "ShieldResult",
           "TunedShield",
           "barrier",
           "cache_dir",
           "compile_library",
           "dynamic_cost",
           "obstacle_gaps",
           "plan_hazard",
           "rollout",
           "tuned_elastic_cost",
           "tuned_violation",
]
