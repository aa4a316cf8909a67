"""The vectorised simulator: the numpy engine (:mod:`.engine`), the fused numba kernels for
large fleets (:mod:`.kernels`), and running a named scenario to a verdict and files (:mod:`.run`)."""
