"""Warp kernels and their framework-free launchers (installed as ``warp_obs.kernels``).

Nothing here imports torch: launchers take ``wp.array`` arguments, a Warp device and an
optional Warp stream. The torch boundary lives in ``warp_obs._torch``.
"""
