"""gta-app: run and steer the GTA-VLA policy on an AgileX Piper arm."""

__version__ = "0.1.0"
