import importlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # the package without installing it
REPO = os.path.dirname(os.path.dirname(HERE))

# Without the package's requirements (torch, numpy, safetensors, pypng) the tests are not
# collected; test__requirements.py then reports one skip naming what is missing, so that
# `pytest python/` exits cleanly (0, "1 skipped") instead of failing at import.
REQUIREMENTS = ("torch", "numpy", "safetensors", "png")


def _missing():
    out = []
    for m in REQUIREMENTS:
        try:
            importlib.import_module(m)
        except ImportError:
            out.append(m)
    return out


MISSING = _missing()
collect_ignore_glob = ["test_[!_]*.py"] if MISSING else []
