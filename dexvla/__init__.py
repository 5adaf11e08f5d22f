"""dexvla: a Vision-Language-Action toolbox (Dexdata datasets, modular VLA policies, training, serving)."""

__version__ = "0.1.0"
