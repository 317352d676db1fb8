"""The compiled part of hybridviz (the rest is in pyproject.toml): the lock-step's whole controller step
and the plant's step.

Optional: where it cannot be built (no C compiler), every simulation takes the reference controller's
step by itself and the plant steps through pymunk's cffi calls and Pinocchio (hybridviz.sim.compiled),
and ``python app.py bench`` says which one it measured.
"""

from setuptools import Extension, setup

FLAGS = ["-O2", "-std=c99", "-ffp-contract=off"]  # no fused multiply-add: the same sums as the Python code

setup(ext_modules=[Extension(f"hybridviz.sim.{name}", [f"hybridviz/sim/{name}.c"], optional=True,
                             depends=["hybridviz/sim/_chipmunk.h"], extra_compile_args=FLAGS)
                   for name in ("_lockstep", "_plant")])
