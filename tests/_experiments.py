"""Imports a script of `experiments/` (not a package) as a module, for its tests."""

import importlib
import os
import sys

EXPERIMENTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments")


def load(name: str):
    if EXPERIMENTS not in sys.path:
        sys.path.insert(0, EXPERIMENTS)  # the scripts import `_bench_util` and each other
    return importlib.import_module(name)
