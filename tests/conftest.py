"""Test-suite settings shared by every test file."""

import os

from hypothesis import settings

# In CI, hypothesis draws the same examples every run (a red CI must be reproducible);
# locally it explores new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def pytest_report_header(config):
    """The CPU level the run computes at: numpy's SIMD kernels in use, numba's target CPU."""
    import numba
    import numpy as np

    try:
        from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__
    disabled = os.environ.get("NPY_DISABLE_CPU_FEATURES", "").split()
    found = [f for f in __cpu_dispatch__ if __cpu_features__.get(f) and f not in disabled]
    return (f"numpy {np.__version__} kernels: baseline {' '.join(__cpu_baseline__)}, dispatched "
            f"{' '.join(found) or 'none'}; numba CPU {os.environ.get('NUMBA_CPU_NAME') or numba.config.CPU_NAME or 'host'}")
