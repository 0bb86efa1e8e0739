"""The ``puppet`` command line."""
