"""Process exit codes of every gta-app command: one vocabulary, tabled in README.md."""

EXIT_OK = 0
EXIT_FAILED = 1  # the command ran and failed: doctor found a problem, a calibration or demonstration failed
EXIT_USAGE = 2  # a bad option, setup, file or device; nothing was started and nothing written
EXIT_HARDWARE = 3  # the arm or a camera could not be reached at start
EXIT_RECORDING = 4  # the episode ran but its recording failed (e.g. disk full); `recover` rebuilds what reached the disk
EXIT_INTERRUPTED = 130  # Ctrl-C, after the clean stop (arm held, recording closed)
