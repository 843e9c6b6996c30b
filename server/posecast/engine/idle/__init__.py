"""Idle motion for a crowd: the batched crowd state and tick (``crowd``), decisions, clip
selection, the idle library, profiles, and the pose kernels (``kernels/``)."""
