"""Base-station pieces: centralized CBF filter, goal issuing."""
