"""Build the graph, prune by demand, schedule, supervise, hot-swap."""

from .engine import Runtime
from .process import for_processing

__all__ = ["Runtime", "for_processing"]
