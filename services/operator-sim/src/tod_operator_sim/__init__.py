"""Simulated remote operator: missions on a synthetic city grid, route planning,
and a closed-loop driver that follows the route from (delayed, noisy) telemetry.

The modules here are pure (no I/O); the Zenoh service shell wraps them.
"""
