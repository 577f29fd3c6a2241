"""RoboBERT: a language-conditioned visuomotor diffusion policy (BERT + CLIP ViT + fusion decoder +
ConditionalUnet1D), trained in two stages, evaluated on CALVIN's long-horizon protocol, and served to
real robots. See the README for the data flow and the command-line verbs."""

__version__ = "0.1.0"
