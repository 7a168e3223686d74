"""LFX (CMNeXt + FoP-ASM) rebuilt from fopasm: models, data, metrics and training for UrbanLF and DUTLF-V2."""
