"""The robot: the NSB controller as pure functions over numpy arrays, and the robot node around it."""
