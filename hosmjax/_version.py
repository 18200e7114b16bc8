"""The package version (the single source: the package metadata reads it too)."""

__version__ = "0.1.0"
