"""Optimisation: the design loop (:mod:`fem.optim.optimize`), the optimisers behind one interface (own MMA,
NLopt CCSA: :class:`fem.optim.interface.Optimizer`), their shared types, and test problems for them
(:mod:`fem.optim.problems`)."""
