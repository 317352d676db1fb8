"""The compiled part of hybridviz (the rest is in pyproject.toml): the lock-step's whole controller step
and the plant's step.

Optional: where it cannot be built (no C compiler), every simulation takes the reference controller's
step by itself and the plant steps through pymunk's cffi calls and Pinocchio (hybridviz.sim.compiled),
and ``python app.py bench`` says which one it measured.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("hybridviz.sim._lockstep", ["hybridviz/sim/_lockstep.c"], optional=True,
                             extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off"]),
                   Extension("hybridviz.sim._plant", ["hybridviz/sim/_plant.c"], optional=True,
                             extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off"])])
