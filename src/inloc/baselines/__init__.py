"""Baselines of the paper's comparison (Table 1, Figure 5): SparsePE, Direct 2D-3D matching, BoW retrieval
(DisLoc family) and ``run_ablation``, which runs them next to DensePE / DensePV on one database.

They reuse the pipeline's stages (``inloc.pose.pnp``, ``inloc.verify``, the Localizer's retrieval), never the
other way round. Import the submodules directly; this package imports nothing heavy on its own.
"""
