"""`python -m gta_app` is the `gta-app` command."""

from gta_app.cli import entry

entry()
