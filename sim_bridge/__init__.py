"""The world the flight software flies in: dynamics, the exosystem, the oracle (model-based optimum)."""
