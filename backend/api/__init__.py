"""HTTP/WebSocket API (the only place FastAPI is imported)."""
