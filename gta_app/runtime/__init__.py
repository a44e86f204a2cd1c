"""The live pipeline: workers, control loop, safety, console and the episode session."""
