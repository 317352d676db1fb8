"""The simulation: the pymunk plant, the paper's controller (Figure 7), its fast path and the worker pool
that steps a class's simulations (docs/design.md, "The simulation"). Imports nothing from ``ui``."""
