"""`gta-app train`: the reference's objective on `gta-app export` data (data, augment, objective, loop)."""
