"""The one clock of the application.

Stamps are integer nanoseconds of wall time (what SocketCAN kernel stamps and RealSense
global time use); scheduling uses the monotonic clock so wall-time steps never stall a loop.
"""

import time

wall_ns = time.time_ns
monotonic = time.monotonic
monotonic_ns = time.monotonic_ns
