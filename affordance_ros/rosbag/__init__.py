"""Bags: reading and writing, the replay engine and its report, live play / record."""
