"""The ADP learner: data-driven value iteration (``core``) and, on the bus, its service node."""
