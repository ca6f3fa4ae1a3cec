"""The version of cosim (a leaf module: logs and stores record it)."""

__version__ = "0.2.0"
