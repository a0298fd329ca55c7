"""PCADS detector service: context-aware (and later physics-informed) FDI detection."""

from tod_detector import native as _native

_native.install_guard()  # the compiled core only while it matches its sources (tod_detector.native)
