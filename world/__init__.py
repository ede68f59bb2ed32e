"""The world: scenarios, integration, collisions, metrics, recording, the reference simulator and
the world node."""
