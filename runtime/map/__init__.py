"""The map format: a versioned folder of memory-mappable arrays and a JSON header."""
