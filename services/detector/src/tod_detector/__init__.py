"""PCADS detector service: context-aware (and later physics-informed) FDI detection."""
