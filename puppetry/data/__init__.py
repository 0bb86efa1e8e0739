"""Data shipped with the package (see each file's notice)."""
