"""Frame directories (native, TUM RGB-D, 7-Scenes) read lazily and written atomically."""
