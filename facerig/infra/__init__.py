"""What every stage may use and none owns: restart delays (backoff), log output that never blocks (logoutput)."""
