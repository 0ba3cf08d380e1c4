"""The zarr episode store in DP3's layout, MCAP logs and dataset tools. Standalone: no dependency on ``collect``,
``policy`` or ``viewer``."""
