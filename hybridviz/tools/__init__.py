"""Tools for the command line: the headless simulate command, bench, soak, the class load generator and
hostcheck (docs/performance.md). Only :mod:`hybridviz.cli` imports them."""
