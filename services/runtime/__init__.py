"""The shared service runtime: bus, node loop, rate keeping, heartbeat, config, logging."""
