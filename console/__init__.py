"""needle-console viser console: a client of the backend API (stream in, press out)."""
