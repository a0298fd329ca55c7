"""Shared helpers of the PCADS stack: pure geometry and maneuver logic, plus thin adapters."""
