"""Built-in synthetic driving scenes written in the nuScenes v1.0 table layout."""
