"""The plant/sensor emulator: ``core`` (pure propagation and sensing) and ``node`` (the bus process)."""
