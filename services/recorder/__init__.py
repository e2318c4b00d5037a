"""The recorder: every message on every key of a vehicle into an MCAP file that Foxglove opens."""
