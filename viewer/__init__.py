"""``dp3-view``: a viser web app to browse a dataset's episodes. Not implemented yet (issue #7)."""
