"""Reading and writing: videos, stereo sources, calibrations, manifests, the stage cache, shards."""
