"""Exact greedy farthest point sampling (installed as ``warp_obs.kernels.fps``; docs/design/fps.md).

- ``plan``: which kernel runs a batch, with which launch parameters (``plan.choose``);
- ``lane``, ``block``: one block a cloud over Morton-sorted, pruned buckets (the CPU's kernel;
  CUDA's for batches that fill the GPU);
- ``grid``, ``rounds``: a few large clouds, each split over several blocks that meet once a
  pick (grid) or once a round of proven picks (rounds) (CUDA);
- ``common``: what they share: the greedy step's arithmetic, the Morton sort and buckets, the
  blocks' keys and slots, block reductions with one barrier each.
"""
