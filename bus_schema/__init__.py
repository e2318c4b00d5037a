"""The bus contract (one message type per stream) and the runtime every process on the bus shares.

Ground floor: imports nothing of ours. The streams and the node runtime arrive with the Zenoh pipeline.
"""
