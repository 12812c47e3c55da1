"""Per-robot pieces: velocity commander, local CBF filter, motion mapper."""
