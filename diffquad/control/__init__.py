"""The controller side of the world: protocol, allocation, sensors, flatness, filters and the controller registry."""
