"""Camera model, rigid-body geometry, trajectories, errors: the layer everything else stands on."""
