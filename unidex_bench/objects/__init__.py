"""Object specs, procedural YCB proxies and their loader."""
