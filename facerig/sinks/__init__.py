"""Outputs: each sink gets finished frames through its own bounded queue and never blocks the loop."""
