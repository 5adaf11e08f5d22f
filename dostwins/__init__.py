"""DOS-Twins: a Real2Sim digital-twin simulator for evaluating robot policies."""

__version__ = "0.1.0"
