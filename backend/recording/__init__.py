"""Recording: the SQLite study store, full-rate MCAP files, the recorder that fills them, export and replay CLI."""
