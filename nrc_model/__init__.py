"""Neural Radiance Field Codebooks: the model, its training loop and its evaluation.

configs (every config dataclass and the presets; no torch)   typed (dicts into config dataclasses)
the parts: encoder projection codebook variation decoder render, wired in model (NRC)
checkpoint (the checkpoint's format)   distributed (device, ranks, generators)
run_dir (a run directory's files)   train (the loop)   eval/ (the evaluation commands)
"""
