"""Pure numerical kernels shared by the oracle (``sim_bridge``) and the learner (``services``).

This package sits on the ground floor beside ``bus_schema`` and imports nothing of ours. It holds only
model-free mathematics: the Kronecker bookkeeping of the paper's notation, the value-iteration driver
(one loop for Algorithm 1 and Algorithm 2, so their step rules cannot drift apart) and the constrained
least-squares solve behind Problem 1. Neither side can leak the plant model to the other through it.
"""
