"""The parameter store: one table of operator-tunable values with their ranges, on the bus."""
