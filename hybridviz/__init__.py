"""hybridviz: West & Asada's (1985) hybrid position/force control, taught in the browser.

Conventions (world axes, twists, wrenches, joint order) are in README.md and ../shared/DESIGN.md.
The core (everything here outside ``ui/``) never imports viser.
"""

__version__ = "0.1.0"
