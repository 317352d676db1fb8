"""The compiled part of hybridviz (the rest is in pyproject.toml): the lock-step's whole controller step.

Optional: where it cannot be built (no C compiler), every simulation takes the reference controller's
step by itself (hybridviz.sim.compiled), and ``python app.py bench`` says which one it measured.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("hybridviz.sim._lockstep", ["hybridviz/sim/_lockstep.c"], optional=True,
                             extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off"])])
