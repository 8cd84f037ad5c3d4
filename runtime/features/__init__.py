"""Local features and global descriptors behind two small protocols, and the factory."""
