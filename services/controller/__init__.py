"""Guidance and control: the mode machine that explores, tracks on learned gains, and falls back to SAFE."""
