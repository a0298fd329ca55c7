"""PCADS detector service: context-aware (and later physics-informed) FDI detection."""

from tod_common.native import install_guard
from tod_detector.native import GROUP

install_guard(GROUP)  # the compiled core only while it matches its sources (tod_common.native)
