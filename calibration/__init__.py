"""Camera models, hand-eye calibration and the setup files of each cell."""
