"""pipeline: ground truth, allo-centric crops, Zarr shards, the stage runner and the CLI (top floor)."""
