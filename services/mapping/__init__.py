"""Mapping: the direct feature mapping y_D = A x + b (paper section 4.2.1, 5)."""
