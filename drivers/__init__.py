"""Hardware drivers and their stand-ins (simulated and replayed), behind small Protocols."""
