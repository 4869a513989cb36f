"""Evaluation of a trained NRC, one idea per module.

configs (each command's settings, the ablation's variants; no torch)
frames (which frames, read and decoded)   protocol (the pixels scored, the two ground truths)
codes (a checkpoint loaded, its code per pixel)   metrics (ARI, NMI, purity, depth order)
baselines (k-means on colour: per frame and across frames; random)   segment (scores)
depth_order   figures (codebook sheet, categories, curves)   features (export-features)
ablate (the paper's Table 5)   report (the result tables, as text; no torch)
"""
