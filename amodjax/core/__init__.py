"""The simulator: scenarios (the city as arrays), the pure-functional environment and its parts, the episode loop."""
