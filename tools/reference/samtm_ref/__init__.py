"""PyTorch reference of the ATM planner and track-guided policy, written from
shared/docs/atm-reference.md for samtm's golden tests and benchmarks."""

from .config import ATM_BC_POLICY, ATM_PLANNER, ATM_POLICY, PlannerDims, PolicyDims
from .grid import double_grid
from .planner import TrackPlanner
from .policy import TrackPolicy

__all__ = [
    "ATM_BC_POLICY",
    "ATM_PLANNER",
    "ATM_POLICY",
    "PlannerDims",
    "PolicyDims",
    "TrackPlanner",
    "TrackPolicy",
    "double_grid",
]
