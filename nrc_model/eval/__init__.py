"""Evaluation of a trained NRC, one idea per module.

frames (which frames, read and decoded)   protocol (the pixels scored, the two ground truths)
codes (a checkpoint loaded, its code per pixel)   metrics (ARI, NMI, purity, depth order)
baselines (k-means on colour: per frame and across frames; random)   segment (scores, tables)
depth_order   figures (codebook sheet, categories, curves)   features (export-features)
ablate (the paper's Table 5)
"""
