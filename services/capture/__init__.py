"""The capture service (skeleton sources onto the bus)."""
