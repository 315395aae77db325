"""nanocal: system identification and calibration of compliant nano-positioning stages."""

__version__ = "0.1.0"
