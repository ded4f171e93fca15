"""Optimisation: the design loop (:mod:`fem.optim.optimize`), the optimisers behind one interface (own MMA,
NLopt CCSA) and their shared types."""
