"""Shared helpers of the PCADS stack: pure geometry and maneuver logic, plus thin adapters."""

from tod_common.native import GROUP, install_guard

install_guard(GROUP)  # the compiled authentication only while it matches its source (tod_common.native)
