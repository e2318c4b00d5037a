"""The independent abort monitor: orders the retreat when a later one could no longer keep the deputy off the chief."""
