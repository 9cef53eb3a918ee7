"""siamdepth pipeline: cached stages from stereo recordings to disparity."""
