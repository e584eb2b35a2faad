"""Trial protocol engine: protocols and schedules, blinded sessions, scoring, statistics and reports."""
