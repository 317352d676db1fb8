"""hybridviz: West & Asada's (1985) hybrid position/force control, taught in the browser.

The paper's math sits at the top of the package, the simulation in ``sim/``, the browser app in ``ui/``
and the command-line tools in ``tools/``; conventions, layers and the why are in docs/design.md.
"""

__version__ = "0.1.0"
