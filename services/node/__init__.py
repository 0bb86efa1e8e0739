"""Service process entry point."""
