"""The ground layer: values, clocks, latest-value slots and shared names.

Everything above (drivers, calibration, the app) may import it; it imports nothing of them.
"""
