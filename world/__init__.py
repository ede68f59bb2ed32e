"""The world: scenarios, integration, collisions, metrics, recording, the reference simulator, the world node."""
