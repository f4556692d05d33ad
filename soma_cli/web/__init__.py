"""Local web tools served by soma commands (standard-library HTTP; pages are static files, no build step)."""
