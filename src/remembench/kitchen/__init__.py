"""The kitchen world: fixtures built from MJCF primitives, movable objects, cameras, fast rendering."""
