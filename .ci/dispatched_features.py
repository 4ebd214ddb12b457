"""Print the SIMD features numpy dispatches to at run time on this build, space-separated:
the value of NPY_DISABLE_CPU_FEATURES that leaves numpy at its baseline kernels."""

try:
    from numpy._core._multiarray_umath import __cpu_dispatch__
except ImportError:  # numpy < 2
    from numpy.core._multiarray_umath import __cpu_dispatch__

print(" ".join(__cpu_dispatch__))
