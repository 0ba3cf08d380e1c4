"""``dp3-view``: a viser web app that browses every episode of a DP3 dataset (uses ``collect``'s scene components)."""
