"""GTA-VLA policy: checkpoints, prompt and CoT, reasoner, action head, action spaces."""
