"""cdpr: offline state estimation for cable-driven parallel robots (Bettega et al., MSD 2023)."""

__version__ = "0.1.0"
