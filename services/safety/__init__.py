"""Run-time assurance: the safety constraints and the filter that keeps them (services/safety/core.py)."""
