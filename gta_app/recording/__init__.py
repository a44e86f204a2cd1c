"""Episode recordings: MCAP topics and schemas, the writer thread, reading and recovery."""
