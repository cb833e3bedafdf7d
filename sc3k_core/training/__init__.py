"""Self-supervised training: the trainer, the paper's losses and the sc3k-train command
(`python -m sc3k_core.training` under torchrun).
"""
