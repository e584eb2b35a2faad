"""Estimation: insertion phase tracking (and, later, DOB + RLS friction estimation)."""
